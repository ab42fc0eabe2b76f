"""The batch entry (dels_blender/batch.py) in process and as its own Blender process."""
import os
import subprocess
import sys

import bpy

from . import fake_core
from . import harness as h


def _ply_vertex_count(path):
    with open(path, "rb") as f:
        head = f.read(2000).split(b"end_header")[0].decode("ascii", "replace")
    for line in head.splitlines():
        if line.startswith("element vertex"):
            return int(line.split()[-1]), head
    return 0, head


def test_batch_main_in_process(tmp_path):
    from dels_blender import batch
    from dels_blender.samples import synthetic as synth
    h.fresh()
    d = synth.make_scene(str(tmp_path / "s"))
    blend, ply = str(tmp_path / "out" / "r.blend"), str(tmp_path / "out" / "r.ply")
    with fake_core.installed():
        code = batch.main(["--colmap", d["sparse"], "--images", d["images"],
                           "--refs", "view_00.png,view_02", "--blend", blend, "--ply", ply,
                           "--max-size", "48", "--output", "both"])
        assert code == 0
        assert fake_core.CALLS[-1][1].refs == ["view_00", "view_02"]
    n, head = _ply_vertex_count(ply)
    assert n > 1000 and "red" in head, head
    assert os.path.isfile(blend)
    assert batch.main(["--colmap", d["sparse"], "--refs", "nope.png"]) == 1
    assert batch.main(["--colmap", str(tmp_path / "missing")]) == 1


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


def test_batch_process_real_core(tmp_path):
    """The full headless job as a separate process with the real core (random weights until
    the trained ones are bundled)."""
    from dels_blender import deps
    from dels_blender.samples import synthetic as synth
    if not deps.have("torch"):
        h.skip("torch missing")
    d = synth.make_scene(str(tmp_path / "s"))
    weights = h.random_weights(tmp_path)
    blend, ply = str(tmp_path / "r.blend"), str(tmp_path / "r.ply")
    r = subprocess.run(_blender_cmd(["--colmap", d["sparse"], "--images", d["images"],
                                     "--refs", "view_01.png", "--blend", blend, "--ply", ply,
                                     "--max-size", "64", "--sources", "2", "--beta", "0",
                                     "--device", "cpu", "--threads", "1", "--weights", weights,
                                     "--iterations", "fast"]),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert os.path.isfile(blend) and _ply_vertex_count(ply)[0] > 0


def test_batch_from_photos_in_process(tmp_path):
    """--photos: cameras solved with pycolmap, then the stand-in core; a .ply comes out."""
    from dels_blender import batch, deps
    from dels_blender.samples import synthetic as synth
    if not deps.have("pycolmap"):
        h.skip("pycolmap missing")
    h.fresh()
    d = synth.make_scene(str(tmp_path / "p"), n_views=5, W=320, H=240, spread=0.9)
    ply = str(tmp_path / "p.ply")
    with fake_core.installed():
        assert batch.main(["--photos", d["images"], "--refs", "view_02.png", "--ply", ply,
                           "--max-size", "64"]) == 0
        assert fake_core.CALLS[-1][1].refs == ["view_02"]
    assert _ply_vertex_count(ply)[0] > 100
