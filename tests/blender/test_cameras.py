"""Cameras in: OpenCV <-> Blender conversion, COLMAP import (pinhole and distorted), bad input."""
import os

import numpy as np
import bpy
from mathutils import Quaternion, Vector
from bpy_extras.object_utils import world_to_camera_view

from . import harness as h


def _random_pose(rng):
    q = rng.normal(size=4)
    R = np.array(Quaternion(q / np.linalg.norm(q)).to_matrix())
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3)
    return T


def test_round_trip_projection_agrees_to_001_px():
    """Known 3D points through the Blender camera (world_to_camera_view) and through K and
    cam_from_world agree to 0.01 px; K and the pose also come back from the Blender camera."""
    from dels_blender.bridge import camera as bc
    scene = h.fresh()
    rng = np.random.default_rng(1)
    cases = [(640, 480, 500, 500, 320, 240), (640, 480, 520, 480, 300.3, 250.7),
             (480, 640, 450, 470, 250, 300), (300, 1000, 800, 700, 140, 520),
             (1000, 300, 500, 900, 520, 130), (64, 48, 61.1, 61.1, 32.3, 23.8)]
    worst = 0.0
    for W, H, fx, fy, cx, cy in cases:
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        T = _random_pose(rng)
        obj = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
        scene.collection.objects.link(obj)
        bc.apply_to_camera(obj, K, T, W, H)
        bc.use_camera_resolution(scene, obj)
        bpy.context.view_layer.update()
        Xc = np.stack([rng.uniform(-1, 1, 40), rng.uniform(-1, 1, 40), rng.uniform(1, 8, 40)], 1)
        X = (Xc - T[:3, 3]) @ T[:3, :3]
        uv = Xc[:, :2] / Xc[:, 2:] * [fx, fy] + [cx, cy]
        for x, u in zip(X, uv):
            p = world_to_camera_view(scene, obj, Vector(x))
            ub = np.array([p.x * W, (1.0 - p.y) * H])
            worst = max(worst, float(np.abs(ub - u).max()))
            assert abs(p.z - np.linalg.norm(0) - (T[:3, :3] @ x + T[:3, 3])[2]) < 1e-4
        K2, w2, h2 = bc.camera_intrinsics(scene, obj)
        assert (w2, h2) == (W, H)
        assert np.allclose(K2, K, atol=1e-3 * max(W, H) / 1000 + 1e-4), (K2, K)
        assert np.allclose(bc.cam_from_world_from_blender(obj.matrix_world), T, atol=1e-5)
    assert worst < 0.01, worst


def test_import_colmap_cameras_photos_points(tmp_path):
    from dels_blender.bridge import camera as bc
    scene = h.fresh()
    d = h.import_synth(tmp_path)
    cams = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
    assert [o.name for o in cams] == [n[:-4] for n in d["names"]]
    for o, (K, T) in zip(cams, d["cams"]):
        img = bc.background_image(o)
        assert img is not None and os.path.basename(img.filepath) == o.name + ".png"
        assert tuple(img.size) == (d["W"], d["H"])
        K2, w, hh = bc.camera_intrinsics(scene, o)
        assert (w, hh) == (d["W"], d["H"])
        assert np.allclose(K2, K, atol=1e-4)
        assert np.allclose(bc.cam_from_world_from_blender(o.matrix_world), T, atol=1e-6)
        assert o["dels_image_name"] == o.name + ".png"
    sparse = [o for o in scene.objects if o.get("dels_sparse")]
    assert len(sparse) == 1 and len(sparse[0].data.vertices) == len(d["points"])
    assert any(c.name.startswith("DELS Cameras") for c in bpy.data.collections)
    # the sparse points project where the COLMAP cameras put them, through Blender's camera
    o, (K, T) = cams[1], d["cams"][1]
    bc.use_camera_resolution(scene, o)
    bpy.context.view_layer.update()
    for x in d["points"][:20]:
        xc = T[:3, :3] @ x + T[:3, 3]
        u = xc[:2] / xc[2] * [K[0, 0], K[1, 1]] + K[:2, 2]
        p = world_to_camera_view(scene, o, Vector(x))
        assert np.abs(np.array([p.x * d["W"], (1 - p.y) * d["H"]]) - u).max() < 0.01


def test_import_distorted_model_is_undistorted(tmp_path):
    from dels_blender import deps
    from dels_blender.bridge import camera as bc
    if not deps.have("pycolmap"):
        h.skip("pycolmap missing")
    scene = h.fresh()
    d = h.import_synth(tmp_path, distorted=True)
    cams = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
    assert len(cams) == len(d["names"])
    for o, (K, T) in zip(cams, d["cams"]):
        img = bc.background_image(o)
        path = bpy.path.abspath(img.filepath)
        assert "_undistorted" in path and os.path.isfile(path), path
        K2, w, hh = bc.camera_intrinsics(scene, o)
        # zero distortion: the undistorted pinhole camera is the same camera
        assert np.allclose(K2[:2, :2], K[:2, :2], rtol=1e-3), (K2, K)
        assert np.allclose(bc.cam_from_world_from_blender(o.matrix_world), T, atol=1e-5)


def test_import_bad_inputs_report_one_line(tmp_path):
    h.fresh()
    with h.expect_error("not found"):
        bpy.ops.dels.import_colmap(directory=str(tmp_path / "nope"), image_directory=str(tmp_path))
    empty = tmp_path / "empty"
    empty.mkdir()
    with h.expect_error("model"):
        bpy.ops.dels.import_colmap(directory=str(empty), image_directory=str(empty))
    # an empty model: files present, no images
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (empty / f).write_text("# empty\n")
    with h.expect_error(""):
        bpy.ops.dels.import_colmap(directory=str(empty), image_directory=str(empty))
    # a photo missing from the image folder
    d = h.synth_scene(tmp_path / "s")
    os.remove(os.path.join(d["images"], d["names"][1]))
    with h.expect_error("not found"):
        bpy.ops.dels.import_colmap(directory=d["sparse"], image_directory=d["images"])
    assert not [o for o in bpy.data.objects if o.type == "CAMERA"]


def test_scene_cameras_with_a_background_photo_are_input_as_they_are(tmp_path):
    """A camera made by hand (sensor fit AUTO, any lens and shift) with a photo as background:
    its K comes from the photo's size and agrees with Blender's own projection."""
    import cv2
    from dels_blender.bridge import camera as bc
    from dels_blender.bridge import views as bv
    scene = h.fresh()
    rng = np.random.default_rng(5)
    for W, H, fit in ((96, 72, "AUTO"), (60, 100, "AUTO"), (80, 50, "VERTICAL")):
        path = str(tmp_path / f"photo_{W}x{H}.png")
        cv2.imwrite(path, rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        obj = bpy.data.objects.new(f"hand_{W}", bpy.data.cameras.new(f"hand_{W}"))
        scene.collection.objects.link(obj)
        obj.data.lens, obj.data.sensor_fit, obj.data.sensor_height = 35.0, fit, 20.0
        obj.data.shift_x, obj.data.shift_y = 0.05, -0.03
        obj.matrix_world = __import__("mathutils").Matrix(
            bc.world_from_blender_camera(_random_pose(rng)).tolist())
        bg = obj.data.background_images.new()
        bg.image = bpy.data.images.load(path)
        scene.render.resolution_x, scene.render.resolution_y = 1920, 1080   # not the photo's
        v = bv.camera_view(scene, obj)
        assert (v.width, v.height) == (W, H) and v.image_path == path and v.image is None
        scene.render.resolution_x, scene.render.resolution_y = W, H
        bpy.context.view_layer.update()
        T = v.cam_from_world
        for _ in range(10):
            xc = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(2, 5)])
            x = T[:3, :3].T @ (xc - T[:3, 3])
            u = xc[:2] / xc[2] * [v.K[0, 0], v.K[1, 1]] + v.K[:2, 2]
            p = world_to_camera_view(scene, obj, Vector(x))
            assert np.abs(np.array([p.x * W, (1 - p.y) * H]) - u).max() < 0.01, (fit, W, H)
