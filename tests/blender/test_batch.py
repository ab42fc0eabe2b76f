"""The batch entry (dels_blender/batch.py) in process and as its own Blender process."""
import os
import subprocess
import sys

import bpy
import numpy as np

from . import harness as h


def _ply_vertex_count(path):
    with open(path, "rb") as f:
        head = f.read(2000).split(b"end_header")[0].decode("ascii", "replace")
    for line in head.splitlines():
        if line.startswith("element vertex"):
            return int(line.split()[-1]), head
    return 0, head


def _fast(weights):
    return ["--max-size", "48", "--sources", "1", "--iterations", "fast", "--device", "cpu",
            "--threads", "1", "--weights", weights]


def test_batch_refine_cameras_keeps_the_camera_objects(tmp_path):
    """--refine-cameras reaches the job through the panel's setting; the refined poses serve the
    reconstruction, and the scene's camera objects stay as imported."""
    from dels_blender import batch
    h.fresh()
    sample = os.path.join(h.ROOT, "dels_blender", "samples", "synth_room")
    code = batch.main(["--colmap", os.path.join(sample, "sparse"), "--images", os.path.join(sample, "images"),
                       "--refs", "view_001.png", "--no-fuse", "--refine-cameras", *_fast(h.random_weights())])
    assert code == 0
    summ = h.summary(bpy.data.collections["DELS Reconstruction"])
    assert summ["config"]["refine_cameras"] == "on"
    rep = summ["camera_refinement"]
    # the views the job uses: the reference with (at least) two sources
    assert len(rep["refined"]) == 3 and "view_001" in rep["refined"] and rep["reprojection_after_px"] < 1.0
    # the imported cameras, untouched: a second import of the same model has the same poses
    poses = {o.name: [list(r) for r in o.matrix_world] for o in bpy.data.objects if o.type == "CAMERA"}
    h.fresh()
    assert batch.main(["--colmap", os.path.join(sample, "sparse"), "--images", os.path.join(sample, "images"),
                       "--refs", "view_001.png", "--no-fuse", *_fast(h.random_weights())]) == 0
    again = {o.name: [list(r) for r in o.matrix_world] for o in bpy.data.objects if o.type == "CAMERA"}
    assert poses.keys() == again.keys()
    for k in poses:
        np.testing.assert_allclose(poses[k], again[k], atol=1e-6)


def test_batch_main_in_process(tmp_path):
    from dels_blender import batch
    h.fresh()
    d = h.synth_scene(tmp_path / "s")
    blend, ply = str(tmp_path / "out" / "r.blend"), str(tmp_path / "out" / "r.ply")
    code = batch.main(["--colmap", d["sparse"], "--images", d["images"],
                       "--refs", "view_000.png,view_002", "--blend", blend, "--ply", ply,
                       "--output", "both", "--no-subpartition", "--no-refiner", "--no-second-search", "--no-multiview", "--no-propagation", "--no-plane-fill", "--no-smoothing", "--no-weak-fill", "--no-edge-select", "--no-cross-view", "--paper-fusion", *_fast(h.random_weights())])
    assert code == 0
    coll = bpy.data.collections["DELS Reconstruction"]
    summ = h.summary(coll)
    assert summ["refs"] == ["view_000", "view_002"]
    assert summ["config"]["search"]["subpartition"] is False
    assert summ["config"]["search"]["refiner"] is False
    assert summ["config"]["search"]["second_search"] is False
    assert summ["config"]["search"]["multiview"] is False
    assert summ["config"]["fusion"]["coherent"] is False
    assert summ["config"]["fusion"]["propagate"] is False
    assert summ["config"]["fusion"]["plane_fill"] is False
    assert summ["config"]["fusion"]["smooth"] is False
    assert summ["config"]["fusion"]["cross_view"] is False
    assert summ["config"]["fusion"]["weak_fill"] is False
    assert summ["config"]["fusion"]["edge_select"] is False
    n, head = _ply_vertex_count(ply)
    # the .ply holds the fused cloud when there is one, else all the per-view points
    expect = summ["fused_points"] or sum(summ["points_per_view"].values())
    assert n == expect > 0 and "red" in head, head
    assert os.path.isfile(blend)
    assert batch.main(["--colmap", d["sparse"], "--refs", "nope.png"]) == 1
    assert batch.main(["--colmap", str(tmp_path / "missing")]) == 1


def test_batch_preset_sets_the_steps_and_a_flag_adds_to_it(tmp_path):
    from dels_blender import batch
    h.fresh()
    d = h.synth_scene(tmp_path / "s")
    bpy.context.scene.dels_settings.propagation = False   # a setting left in the file: the preset sets every step
    assert batch.main(["--colmap", d["sparse"], "--images", d["images"], "--refs", "view_000.png", "--no-fuse",
                       "--preset", "fast", "--no-smoothing", *_fast(h.random_weights())]) == 0
    cfg = h.summary(bpy.data.collections["DELS Reconstruction"])["config"]
    assert (cfg["search"]["second_search"], cfg["search"]["multiview"], cfg["fusion"]["smooth"]) == (False,) * 3
    assert cfg["search"]["refiner"] and cfg["fusion"]["propagate"] and cfg["fusion"]["cross_view"]
    assert batch.main(["--colmap", d["sparse"], "--preset", "nope"]) == 2   # argparse: a usage error
    # without a preset the file's settings stay, as for every option not given
    h.fresh()
    bpy.context.scene.dels_settings.multiview = False
    assert batch.main(["--colmap", d["sparse"], "--images", d["images"], "--refs", "view_000.png", "--no-fuse",
                       *_fast(h.random_weights())]) == 0
    cfg = h.summary(bpy.data.collections["DELS Reconstruction"])["config"]
    assert cfg["search"]["multiview"] is False and cfg["search"]["second_search"] is True


def _blender_cmd(script_args):
    batch = os.path.join(h.ROOT, "dels_blender", "batch.py")
    if h.in_real_blender():
        return [bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1",
                "--python", batch, "--", *script_args]
    return [sys.executable, batch, "--", *script_args]


def test_batch_process_exits_nonzero_on_failure(tmp_path):
    env = dict(os.environ)
    r = subprocess.run(_blender_cmd(["--colmap", str(tmp_path / "missing"), "--ply",
                                     str(tmp_path / "x.ply")]),
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode != 0, r.stdout + r.stderr
    assert "error" in (r.stderr + r.stdout).lower()
    assert not os.path.exists(tmp_path / "x.ply")


def test_batch_process_on_the_bundled_sample(tmp_path):
    """The README's main job as its own process on the shipped sample (small settings, random
    weights): the .blend and the .ply come out."""
    from dels_blender import deps
    if not deps.have("torch"):
        h.skip("torch missing")
    blend, ply = str(tmp_path / "r.blend"), str(tmp_path / "r.ply")
    r = subprocess.run(_blender_cmd(["--colmap", os.path.join(h.SAMPLE, "sparse"),
                                     "--images", os.path.join(h.SAMPLE, "images"),
                                     "--refs", "view_001.png", "--blend", blend, "--ply", ply,
                                     "--output", "both", *_fast(h.random_weights())]),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert os.path.isfile(blend) and _ply_vertex_count(ply)[0] > 0
    assert "'DELS Reconstruction' with 3 objects" in r.stdout, r.stdout[-2000:]


def test_batch_from_photos_in_process(tmp_path):
    """--photos: cameras solved with pycolmap, then the core; a .ply comes out."""
    from dels_blender import batch, deps
    if not deps.have("pycolmap"):
        h.skip("pycolmap missing")
    h.fresh()
    d = h.synth_scene(tmp_path / "p", **h.SOLVABLE)
    ply = str(tmp_path / "p.ply")
    assert batch.main(["--photos", d["images"], "--refs", "view_002.png", "--ply", ply,
                       *_fast(h.random_weights())]) == 0
    coll = bpy.data.collections["DELS Reconstruction"]
    assert h.summary(coll)["refs"] == ["view_002"]
    assert _ply_vertex_count(ply)[0] > 100
