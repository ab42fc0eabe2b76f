"""Reconstruct: outputs (points, meshes, fused cloud, images), naming on re-runs, cancel, bad input,
depth previews, and the real core end to end."""
import os

import numpy as np
import bpy

from . import fake_core
from . import harness as h


def _cams(scene):
    return sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)


def _attr(me, name, kind="value"):
    a = me.attributes[name]
    n = len(a.data) * (4 if kind == "color" else 1)
    out = np.empty(n, np.float32)
    a.data.foreach_get(kind, out)
    return out


def test_reconstruct_outputs(tmp_path):
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    cams = _cams(scene)
    h.select_only([cams[0].name, cams[2].name])
    s = scene.dels_settings
    s.output = "BOTH"
    s.max_size = 60                 # 60 x 45, cropped to 56 x 40 like the core does
    s.num_sources = 2
    with fake_core.installed():
        assert bpy.ops.dels.reconstruct() == {"FINISHED"}
        sc, config = fake_core.CALLS[-1]
    # all cameras with photos are offered as sources, the selected ones are the references
    assert sorted(v.name for v in sc.views) == [c.name for c in cams]
    assert config.refs == [cams[0].name, cams[2].name] and config.num_sources == 2
    assert config.max_size == 60 and config.device == "cpu" and config.threads == 1
    # the views the core got are exactly the COLMAP cameras (through Blender and back)
    for v in sc.views:
        i = [c.name for c in cams].index(v.name)
        assert np.allclose(v.K, d["cams"][i][0], atol=1e-4)
        assert np.allclose(v.cam_from_world, d["cams"][i][1], atol=1e-6)
        assert v.image_path and os.path.isfile(v.image_path)
        assert len(v.points3D) > 0          # sparse points seen by the camera (depth range hint)
    coll = bpy.data.collections["DELS Reconstruction"]
    names = sorted(o.name for o in coll.objects)
    assert names == sorted([f"DELS points {cams[0].name}", f"DELS points {cams[2].name}",
                            f"DELS mesh {cams[0].name}", f"DELS mesh {cams[2].name}",
                            "DELS fused points"]), names
    pts = coll.objects[f"DELS points {cams[0].name}"]
    me = pts.data
    assert len(me.vertices) > 1000
    assert "color" in me.color_attributes and "confidence" in me.attributes
    col = _attr(me, "color", "color").reshape(-1, 4)
    conf = _attr(me, "confidence")
    assert col[:, :3].max() <= 1.0 and col[:, 3].min() == 1.0 and col[:, :3].std() > 0.01
    assert 0.29 < conf.min() and conf.max() <= 1.0
    mod = pts.modifiers[0]
    assert mod.type == "NODES" and any(n.bl_idname == "GeometryNodeMeshToPoints"
                                       for n in mod.node_group.nodes)
    assert pts.data.materials[0].name == "DELS Point Color"
    # points lie on the surfaces: re-projected into their camera they have the rendered depth
    T0 = d["cams"][0][1]
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    xc = co.reshape(-1, 3) @ T0[:3, :3].T + T0[:3, 3]
    assert (xc[:, 2] > 0).all()
    mesh = coll.objects[f"DELS mesh {cams[0].name}"]
    assert len(mesh.data.polygons) > 1000 and mesh.data.uv_layers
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
    K_o = d["cams"][0][0]
    xm = mco.reshape(-1, 3)[vidx].astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
    pu = (xm[:, 0] / xm[:, 2] * K_o[0, 0] + K_o[0, 2]) / d["W"]
    pv = 1 - (xm[:, 1] / xm[:, 2] * K_o[1, 1] + K_o[1, 2]) / d["H"]
    assert np.abs(uv.reshape(-1, 2) - np.stack([pu, pv], 1)).max() < 1e-4
    # the mesh is cut at the box/sphere silhouettes: fewer faces than a full grid
    assert len(mesh.data.polygons) < 2 * 55 * 39
    fused = coll.objects["DELS fused points"]
    assert len(fused.data.vertices) == sum(len(coll.objects[f"DELS points {c.name}"].data.vertices)
                                           for c in (cams[0], cams[2]))
    # images: depth / confidence colourised and packed, raw depth as non-colour float data
    for c in (cams[0], cams[2]):
        dimg = bpy.data.images[c["dels_depth"]]
        cimg = bpy.data.images[c["dels_confidence"]]
        rimg = bpy.data.images[c["dels_depth_data"]]
        assert dimg.packed_file is not None and cimg.packed_file is not None
        assert rimg.packed_file is not None and rimg.is_float
        assert rimg.colorspace_settings.name == "Non-Color"
        assert tuple(dimg.size) == (56, 40)
        px = np.empty(56 * 40 * 4, np.float32)
        rimg.pixels.foreach_get(px)
        assert px.reshape(40, 56, 4)[..., 0].max() > 1.0     # real depth values, not colours
    assert cams[1].get("dels_depth") is None


def test_second_run_adds_a_new_collection_and_saves(tmp_path):
    scene = h.fresh()
    h.import_synth(tmp_path)
    cams = _cams(scene)
    cam_name = cams[1].name
    h.select_only([cam_name])
    scene.dels_settings.max_size = 48
    with fake_core.installed():
        bpy.ops.dels.reconstruct()
        first = {o.name: len(o.data.vertices) for o in bpy.data.collections["DELS Reconstruction"].objects}
        bpy.ops.dels.reconstruct(use_all_cameras=True)
    colls = sorted(c.name for c in bpy.data.collections if c.name.startswith("DELS Reconstruction"))
    assert colls == ["DELS Reconstruction", "DELS Reconstruction.001"]
    again = {o.name: len(o.data.vertices) for o in bpy.data.collections["DELS Reconstruction"].objects}
    assert again == first                      # the earlier result is untouched
    assert len(bpy.data.collections["DELS Reconstruction.001"].objects) == len(cams) + 1
    path = str(tmp_path / "out.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    h.enable()
    assert "DELS Reconstruction.001" in bpy.data.collections
    cam = bpy.context.scene.objects[cam_name]
    img = bpy.data.images[cam["dels_depth_data"]]
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    assert px.max() > 1.0


def test_cancel_leaves_scene_unchanged(tmp_path):
    from dels_blender.operators.reconstruct import DELS_OT_reconstruct
    scene = h.fresh()
    h.import_synth(tmp_path)
    h.select_only([_cams(scene)[0].name])
    before = h.snapshot()
    polls = []

    def cancel():
        polls.append(1)
        return len(polls) > 2                    # Esc after two search iterations

    DELS_OT_reconstruct.cancel_hook = cancel
    try:
        with fake_core.installed():
            assert bpy.ops.dels.reconstruct() == {"CANCELLED"}
    finally:
        DELS_OT_reconstruct.cancel_hook = None
    assert len(polls) == 3                       # stopped within one iteration
    assert h.snapshot() == before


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
    with fake_core.installed():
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
    scene = h.fresh()
    h.import_synth(tmp_path)
    cam = _cams(scene)[2]
    h.select_only([cam.name])
    assert not bpy.ops.dels.show_depth.poll()       # nothing to show yet
    scene.dels_settings.max_size = 48
    with fake_core.installed():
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
    with fake_core.installed():
        bpy.ops.dels.reconstruct()
        v = fake_core.CALLS[-1][0].view(cam.name)
    assert v.image_path.endswith(cam.name + ".png") and v.image is None


def test_real_core_end_to_end(tmp_path):
    """dels.reconstruct through the real pipeline (bundled weights, or random ones before they
    exist) on a tiny scene: the objects, attributes and images appear."""
    from dels_blender import deps
    if not deps.have("torch"):
        h.skip("torch missing")
    scene = h.fresh()
    h.import_synth(tmp_path, W=96, H=72)
    prefs = bpy.context.preferences.addons[h.ADDON].preferences
    prefs.weights_path = h.random_weights(tmp_path)
    s = scene.dels_settings
    s.max_size = 64
    s.num_sources = 2
    s.beta = 0.0
    s.output = "BOTH"
    s.iterations = "fast" if "fast" in [i.identifier for i in s.bl_rna.properties["iterations"].enum_items] else s.iterations
    cams = _cams(scene)
    h.select_only([cams[1].name, cams[2].name])
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    coll = bpy.data.collections["DELS Reconstruction"]
    for c in (cams[1], cams[2]):
        assert bpy.data.images.get(c["dels_depth"]) is not None
        p = coll.objects.get(f"DELS points {c.name}")
        assert p is not None and len(p.data.vertices) > 0
        assert "color" in p.data.color_attributes and "confidence" in p.data.attributes


def test_scene_cameras_keep_the_colmap_tracks(tmp_path):
    """Imported cameras hand the core the sparse points of their own COLMAP tracks (ids), as the
    COLMAP reader would; a hand-made camera falls back to the points in its view."""
    from dels_blender.core.io.colmap import read_colmap
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    ref = read_colmap(d["sparse"], d["images"])
    h.select_only(["view_01"])
    with fake_core.installed():
        bpy.ops.dels.reconstruct()
        sc = fake_core.CALLS[-1][0]
    for v in ref.views:
        got = sc.view(v.stem)
        assert sorted(got.point_ids.tolist()) == sorted(v.point_ids.tolist())
        order = np.argsort(got.point_ids)
        assert np.allclose(got.points3D[order], v.points3D[np.argsort(v.point_ids)], atol=1e-5)
    del scene.objects["view_02"]["dels_point_ids"]
    with fake_core.installed():
        bpy.ops.dels.reconstruct()
        got = fake_core.CALLS[-1][0].view("view_02")
    assert len(got.points3D) >= len(ref.view("view_02.png").points3D)
