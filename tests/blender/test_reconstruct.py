"""Reconstruct through the real core (random test weights, tiny images): outputs (points, meshes,
fused cloud, images), naming on re-runs, cancel, bad input, depth previews."""
import os

import numpy as np
import pytest
import bpy

from . import harness as h


def _cams(scene):
    return sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)


def _attr(me, name, kind="value"):
    a = me.attributes[name]
    n = len(a.data) * (4 if kind == "color" else 1)
    out = np.empty(n, np.float32)
    a.data.foreach_get(kind, out)
    return out


def _cam_z(obj_or_co, T):
    """Camera-space z of a mesh object's vertices (or of world points) for cam_from_world T."""
    co = obj_or_co
    if not isinstance(co, np.ndarray):
        co = np.empty(len(obj_or_co.data.vertices) * 3, np.float32)
        obj_or_co.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _check_depth_data(img, points, T):
    """The raw depth image holds the depths the points object was back-projected from."""
    w, hh = img.size
    px = np.empty(w * hh * 4, np.float32)
    img.pixels.foreach_get(px)
    z = px.reshape(hh, w, 4)[..., 0]
    zp = _cam_z(points, T)[:, 2]
    assert len(zp) == (z > 0).sum() > 0
    assert np.allclose(np.sort(zp), np.sort(z[z > 0]), rtol=1e-4)


def test_reconstruct_outputs(tmp_path):
    from dels_blender.bridge import views as bviews
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    cams = _cams(scene)
    refs = [cams[0].name, cams[2].name]
    h.select_only(refs)
    s = h.fast_core(scene, sources=2, max_size=60)  # 96 x 72 -> 60 x 45, cropped to 56 x 40
    s.output = "BOTH"
    # what the operator hands the core: every camera with a photo as a source, the selected ones
    # as references, the views exactly the COLMAP cameras (through Blender and back)
    sc, got_refs = bviews.gather(bpy.context, False)
    assert sorted(v.name for v in sc.views) == [c.name for c in cams]
    assert sorted(got_refs) == sorted(refs)
    for v in sc.views:
        i = [c.name for c in cams].index(v.name)
        assert np.allclose(v.K, d["cams"][i][0], atol=1e-4)
        assert np.allclose(v.cam_from_world, d["cams"][i][1], atol=1e-6)
        assert v.image_path and os.path.isfile(v.image_path)
        assert len(v.points3D) > 0          # sparse points seen by the camera (depth range hint)
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    coll = bpy.data.collections["DELS Reconstruction"]
    summ = h.summary(coll)
    # the settings reached the real core once, as its config
    cfg = summ["config"]
    assert sorted(summ["refs"]) == sorted(refs) and sorted(cfg["refs"]) == sorted(refs)
    assert cfg["num_sources"] == 2 and cfg["max_size"] == 60
    assert cfg["device"] == "cpu" and cfg["threads"] == 1 and summ["device"] == "cpu"
    assert tuple(cfg["search"]["iterations"]) == (1, 1, 3)
    assert cfg["search"]["subpartition"] is True     # the default: refined inside the last partition
    assert cfg["search"]["refiner"] is True          # the default: the weights' refiner, where they have one
    assert cfg["search"]["second_search"] is True    # the default: each source searched again from the first map
    assert cfg["search"]["multiview"] is True        # the default: the correlation averaged over all sources
    assert cfg["fusion"]["coherent"] is True         # the default: coherent per-view fusion
    assert cfg["fusion"]["propagate"] is True        # the default: the weights' propagation, where they have one
    assert cfg["fusion"]["plane_fill"] is True       # the default: flat regions take their surroundings' plane
    assert cfg["fusion"]["smooth"] is True           # the default: each depth takes its surface's local plane
    assert cfg["fusion"]["cross_view"] is True       # the default: each view checked against its neighbours' maps
    assert cfg["fusion"]["weak_fill"] is True        # the default: one-colour surfaces take their shadow edges' plane
    assert cfg["fusion"]["edge_select"] is True      # the default: pixels next to depth edges take their colour's depth
    # the default checks the cameras against the photos; Blender's own cameras agree and are kept
    assert cfg["refine_cameras"] == "auto"
    assert summ["camera_refinement"]["agree"] and summ["camera_refinement"]["refined"] == []
    assert cfg["weights"] == h.random_weights()
    assert all(len(summ["sources"][r]) == 2 and r not in summ["sources"][r] for r in refs)
    assert all(summ["resolution"][r] == [56, 40] for r in refs)
    names = sorted(o.name for o in coll.objects)
    fused_name = ["DELS fused points"] if summ["fused_points"] else []
    assert names == sorted([f"DELS points {r}" for r in refs] + [f"DELS mesh {r}" for r in refs]
                           + fused_name), names
    T0, K0 = d["cams"][0][1], d["cams"][0][0]
    pts = coll.objects[f"DELS points {cams[0].name}"]
    me = pts.data
    assert len(me.vertices) == summ["points_per_view"][cams[0].name] > 0
    assert "color" in me.color_attributes and "confidence" in me.attributes
    col = _attr(me, "color", "color").reshape(-1, 4)
    conf = _attr(me, "confidence")
    assert col[:, :3].max() <= 1.0 and col[:, 3].min() == 1.0 and col[:, :3].std() > 0.01
    assert s.beta - 1e-6 <= conf.min() and conf.max() <= 1.0     # below beta: dropped
    mod = pts.modifiers[0]
    assert mod.type == "NODES" and any(n.bl_idname == "GeometryNodeMeshToPoints"
                                       for n in mod.node_group.nodes)
    assert pts.data.materials[0].name == "DELS Point Color"
    # the points are the depth map back-projected: in front of their camera, inside its photo,
    # at the depths of the raw depth image
    xc = _cam_z(pts, T0)
    assert (xc[:, 2] > 0).all()
    u = xc[:, 0] / xc[:, 2] * K0[0, 0] + K0[0, 2]
    v = xc[:, 1] / xc[:, 2] * K0[1, 1] + K0[1, 2]
    assert u.min() > 0 and u.max() < d["W"] and v.min() > 0 and v.max() < d["H"]
    mesh = coll.objects[f"DELS mesh {cams[0].name}"]
    assert 0 < len(mesh.data.polygons) <= 2 * 55 * 39 and mesh.data.uv_layers
    tex = [n for n in mesh.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"]
    assert tex and tex[0].image.name == f"{cams[0].name}.png"
    uv = np.empty(len(mesh.data.loops) * 2, np.float32)
    mesh.data.uv_layers[0].data.foreach_get("uv", uv)
    assert 0.0 <= uv.min() and uv.max() <= 1.0
    # UVs address the full-size photo: vertices projected with the original camera land there
    vidx = np.empty(len(mesh.data.loops), np.int32)
    mesh.data.loops.foreach_get("vertex_index", vidx)
    mco = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", mco)
    xm = _cam_z(mco.reshape(-1, 3)[vidx], T0)
    pu = (xm[:, 0] / xm[:, 2] * K0[0, 0] + K0[0, 2]) / d["W"]
    pv = 1 - (xm[:, 1] / xm[:, 2] * K0[1, 1] + K0[1, 2]) / d["H"]
    assert np.abs(uv.reshape(-1, 2) - np.stack([pu, pv], 1)).max() < 1e-4
    if fused_name:
        fused = coll.objects["DELS fused points"]
        assert len(fused.data.vertices) == summ["fused_points"]
        assert "color" in fused.data.color_attributes and "confidence" in fused.data.attributes
    # images: depth / confidence colourised and packed, raw depth as non-colour float data
    for c in (cams[0], cams[2]):
        dimg = bpy.data.images[c["dels_depth"]]
        cimg = bpy.data.images[c["dels_confidence"]]
        rimg = bpy.data.images[c["dels_depth_data"]]
        assert dimg.packed_file is not None and cimg.packed_file is not None
        assert rimg.packed_file is not None and rimg.is_float
        assert rimg.colorspace_settings.name == "Non-Color"
        assert tuple(dimg.size) == (56, 40) and tuple(cimg.size) == (56, 40)
        # real depth values, not colours: the camera z of the points made from them
        _check_depth_data(rimg, coll.objects[f"DELS points {c.name}"], d["cams"][cams.index(c)][1])
    assert cams[1].get("dels_depth") is None


def test_one_reference_is_its_own_fused_cloud(tmp_path):
    scene = h.fresh()
    h.import_synth(tmp_path)
    cam = _cams(scene)[1].name
    h.select_only([cam])
    h.fast_core(scene).output = "POINTS"
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    coll = bpy.data.collections["DELS Reconstruction"]
    assert sorted(o.name for o in coll.objects) == ["DELS fused points", f"DELS points {cam}"]
    assert (len(coll.objects["DELS fused points"].data.vertices)
            == len(coll.objects[f"DELS points {cam}"].data.vertices) > 0)
    scene.dels_settings.fuse_all = False
    bpy.ops.dels.reconstruct()
    assert [o.name for o in bpy.data.collections["DELS Reconstruction.001"].objects] == \
        [f"DELS points {cam}.001"]


def test_parallel_cameras_without_points_reconstruct_from_the_baseline_guess(tmp_path):
    """Validation scene 9's cameras look the same way and its model has no points: the core used to refuse it with
    "give a depth hint", which Blender has no field for. It now starts at 10x the camera spacing and says so."""
    from dels_blender.core.initial_depth import BASELINE_MULTIPLE, baseline
    from dels_blender.core.io.colmap import read_colmap
    scene = h.fresh()
    d = h.import_synth(tmp_path, seed=10_000_009, views=3, points=0)
    model = read_colmap(d["sparse"], d["images"])
    assert all(len(v.points3D) == 0 for v in model.views)
    cam = _cams(scene)[0].name
    h.select_only([cam])
    h.fast_core(scene, sources=2).output = "POINTS"
    scene.dels_settings.refine_cameras = "OFF"
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    summ = h.summary(bpy.data.collections["DELS Reconstruction"])
    assert summ["initial_depth_source"] == {cam: "baseline"}
    v = model.view(cam + ".png")
    assert summ["initial_depth"][cam] == pytest.approx(BASELINE_MULTIPLE * baseline(v, model), rel=1e-4)


def test_second_run_adds_a_new_collection_and_saves(tmp_path):
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    cams = _cams(scene)
    cam_name = cams[1].name
    h.select_only([cam_name])
    h.fast_core(scene, max_size=48)
    bpy.ops.dels.reconstruct()
    first = {o.name: len(o.data.vertices) for o in bpy.data.collections["DELS Reconstruction"].objects}
    bpy.ops.dels.reconstruct(use_all_cameras=True)
    colls = sorted(c.name for c in bpy.data.collections if c.name.startswith("DELS Reconstruction"))
    assert colls == ["DELS Reconstruction", "DELS Reconstruction.001"]
    again = {o.name: len(o.data.vertices) for o in bpy.data.collections["DELS Reconstruction"].objects}
    assert again == first                      # the earlier result is untouched
    second = bpy.data.collections["DELS Reconstruction.001"]
    fused = 1 if h.summary(second)["fused_points"] else 0
    assert len(second.objects) == len(cams) + fused
    path = str(tmp_path / "out.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    h.enable()
    assert "DELS Reconstruction.001" in bpy.data.collections
    cam = bpy.context.scene.objects[cam_name]
    img = bpy.data.images[cam["dels_depth_data"]]     # packed float data survives save / load
    assert img.packed_file is not None and tuple(img.size) == (48, 32)
    _check_depth_data(img, bpy.data.collections["DELS Reconstruction.001"].objects[f"DELS points {cam_name}.001"],
                      d["cams"][1][1])


def test_cancel_leaves_scene_unchanged(tmp_path):
    """The real pipeline polls cancel() once per search iteration and stops at the first True."""
    from dels_blender.operators.reconstruct import DELS_OT_reconstruct
    scene = h.fresh()
    h.import_synth(tmp_path)
    h.select_only([_cams(scene)[0].name])
    s = h.fast_core(scene)
    s.iterations = "paper"                           # 2 + 2 + 4 iterations per source
    # the camera check polls cancel() on a 0.1 s clock while pycolmap works, so under load it
    # would take more than the polls counted here: this test counts the search's alone
    s.refine_cameras = "OFF"
    before = h.snapshot()
    polls = []

    def cancel():
        polls.append(1)
        return len(polls) > 2                    # Esc after two search iterations

    DELS_OT_reconstruct.cancel_hook = cancel
    try:
        assert bpy.ops.dels.reconstruct() == {"CANCELLED"}
    finally:
        DELS_OT_reconstruct.cancel_hook = None
    assert len(polls) == 3                       # stopped within one iteration
    assert h.snapshot() == before
    assert not [c for c in bpy.data.collections if c.name.startswith("DELS Reconstruction")]


def test_job_thread_cancels_within_an_iteration():
    """The worker-thread machinery of the modal path (no window needed)."""
    import time
    from dels_blender.core.errors import Cancelled
    from dels_blender.operators._job import Job

    def work(progress, cancel):
        for i in range(1000):
            if cancel():
                raise Cancelled()
            progress(i / 1000, f"iteration {i}")
            time.sleep(0.005)
        return "done"

    job = Job(work).start()
    time.sleep(0.05)
    last, done = job.drain()
    assert last is not None and not done
    t = time.time()
    job.cancel()
    job.thread.join(2.0)
    assert not job.thread.is_alive() and time.time() - t < 0.5
    assert isinstance(job.error, Cancelled) and job.result is None
    assert Job(lambda p, c: 42).start().thread.join() is None


def test_bad_inputs_report_one_line(tmp_path):
    from dels_blender import deps
    scene = h.fresh()
    h.fast_core(scene)
    with h.expect_error("select"):
        bpy.ops.dels.reconstruct()
    with h.expect_error("no camera"):
        bpy.ops.dels.reconstruct(use_all_cameras=True)
    d = h.import_synth(tmp_path)
    cams = _cams(scene)
    # a camera without a photo
    lone = bpy.data.objects.new("lonely", bpy.data.cameras.new("lonely"))
    scene.collection.objects.link(lone)
    h.select_only(["lonely"])
    with h.expect_error("has no photo"):
        bpy.ops.dels.reconstruct()
    # a photo that has gone missing
    os.rename(os.path.join(d["images"], d["names"][0]), os.path.join(d["images"], "gone.png"))
    h.select_only([cams[0].name])
    with h.expect_error("not found"):
        bpy.ops.dels.reconstruct()
    # the core's own errors are reports too: a weights file that is not there
    prefs = bpy.context.preferences.addons[h.ADDON].preferences
    prefs.weights_path = str(tmp_path / "missing.safetensors")
    h.select_only([cams[1].name])
    with h.expect_error("weights file not found"):
        bpy.ops.dels.reconstruct()
    prefs.weights_path = h.random_weights()
    # no torch: greyed out with the reason, and a report when called anyway
    deps.SIMULATE_MISSING.add("torch")
    try:
        h.select_only([cams[1].name])
        assert not bpy.ops.dels.reconstruct.poll()
        try:
            bpy.ops.dels.reconstruct()
        except RuntimeError as e:
            assert "poll" in str(e) or "torch" in str(e).lower()
        else:
            raise AssertionError("reconstruct ran without torch")
        from dels_blender.operators.reconstruct import DELS_OT_reconstruct
        op = DELS_OT_reconstruct
        assert deps.torch_missing_reason() and "Install dependencies" in deps.torch_missing_reason()
        assert op.poll(bpy.context) is False
    finally:
        deps.SIMULATE_MISSING.discard("torch")
    assert not [c for c in bpy.data.collections if c.name.startswith("DELS Reconstruction")]


def test_show_depth_and_preview(tmp_path):
    from dels_blender.bridge import views as bviews
    scene = h.fresh()
    h.import_synth(tmp_path)
    cam = _cams(scene)[2]
    h.select_only([cam.name])
    assert not bpy.ops.dels.show_depth.poll()       # nothing to show yet
    h.fast_core(scene, max_size=48)
    bpy.ops.dels.reconstruct()
    bpy.context.view_layer.objects.active = cam
    photo = cam.data.background_images[0].image.name
    assert bpy.ops.dels.show_depth() == {"FINISHED"}
    assert cam.data.background_images[0].image.name == cam["dels_depth"]
    assert scene.camera == cam
    bpy.ops.dels.show_depth(kind="CONFIDENCE")
    assert cam.data.background_images[0].image.name == cam["dels_confidence"]
    bpy.ops.dels.show_depth(kind="PHOTO")
    assert cam.data.background_images[0].image.name == photo
    # the photo comes back as reconstruct input even after a depth map was shown
    bpy.ops.dels.show_depth()
    sc, _ = bviews.gather(bpy.context, False)
    v = sc.view(cam.name)
    assert v.image_path.endswith(cam.name + ".png") and v.image is None
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    coll = bpy.data.collections["DELS Reconstruction.001"]
    assert h.summary(coll)["refs"] == [cam.name]


def test_scene_cameras_keep_the_colmap_tracks(tmp_path):
    """Imported cameras hand the core the sparse points of their own COLMAP tracks (ids), as the
    COLMAP reader would; a hand-made camera falls back to the points in its view."""
    from dels_blender.bridge import views as bviews
    from dels_blender.core.io.colmap import read_colmap
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    ref = read_colmap(d["sparse"], d["images"])
    h.select_only(["view_001"])
    sc, _ = bviews.gather(bpy.context, False)
    for v in ref.views:
        got = sc.view(v.stem)
        assert sorted(got.point_ids.tolist()) == sorted(v.point_ids.tolist())
        order = np.argsort(got.point_ids)
        assert np.allclose(got.points3D[order], v.points3D[np.argsort(v.point_ids)], atol=1e-5)
    del scene.objects["view_002"]["dels_point_ids"]
    sc, _ = bviews.gather(bpy.context, False)
    got = sc.view("view_002")
    assert len(got.points3D) >= len(ref.view("view_002.png").points3D)
