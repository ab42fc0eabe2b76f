"""numpy -> Blender objects: points render their colour, millions of points stay fast, meshes
with UVs, images that keep their data."""
import time

import numpy as np
import bpy

from . import harness as h


def test_points_render_their_colour(tmp_path):
    from dels_blender.bridge import camera as bc
    from dels_blender.bridge import objects as bo
    scene = h.fresh()
    rng = np.random.default_rng(0)
    n = 20000
    xyz = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.zeros(n)], 1)
    rgb = np.zeros((n, 3), np.uint8)
    rgb[:, 0] = 255
    bo.new_points_object("P", xyz, rgb, np.ones(n), radius=0.03)
    cam = bpy.data.objects.new("C", bpy.data.cameras.new("C"))
    scene.collection.objects.link(cam)
    T = np.eye(4)
    T[2, 3] = 3.0
    bc.apply_to_camera(cam, np.array([[40, 0, 16], [0, 40, 16], [0, 0, 1.0]]), T, 32, 32)
    bc.use_camera_resolution(scene, cam)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 2
    scene.cycles.use_denoising = False
    scene.cycles.device = "CPU"
    scene.view_settings.view_transform = "Standard"
    scene.render.filepath = str(tmp_path / "r.png")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(tmp_path / "r.png"))
    px = np.array(img.pixels[:]).reshape(32, 32, 4)
    r, g, b = px[16, 16, :3]
    assert r > 0.9 and g < 0.1 and b < 0.1, px[16, 16]


def test_million_points_and_a_big_mesh_are_fast():
    from dels_blender.bridge import objects as bo
    from dels_blender.core.mesh import depth_to_mesh
    h.fresh()
    n = 1_000_000
    rng = np.random.default_rng(1)
    t = time.time()
    o = bo.new_points_object("many", rng.random((n, 3), np.float32),
                             rng.integers(0, 255, (n, 3), dtype=np.uint8), rng.random(n, np.float32))
    t_points = time.time() - t
    assert len(o.data.vertices) == n and t_points < 10.0, t_points
    K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])
    V, F, UV = depth_to_mesh(np.full((480, 640), 2.0), K, np.eye(4))
    t = time.time()
    m = bo.new_mesh_object("grid", V, F, UV)
    t_mesh = time.time() - t
    assert len(m.data.polygons) == 2 * 479 * 639 and t_mesh < 10.0, t_mesh
    print(f"1M points: {t_points:.2f} s, 612k-triangle mesh: {t_mesh:.2f} s")


def test_mesh_uvs_follow_the_photo():
    from dels_blender.bridge import objects as bo
    from dels_blender.core.mesh import depth_to_mesh
    h.fresh()
    K = np.array([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]])
    V, F, UV = depth_to_mesh(np.full((6, 8), 1.0), K, np.eye(4))
    photo = bo.image_from_rgb("photo", np.zeros((6, 8, 3), np.uint8))
    m = bo.new_mesh_object("m", V, F, UV, photo)
    me = m.data
    loops_uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers[0].data.foreach_get("uv", loops_uv)
    vidx = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", vidx)
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)[vidx]
    uv = loops_uv.reshape(-1, 2)
    # u = (x / z * fx + cx) / W, v = 1 - (y / z * fy + cy) / H
    assert np.allclose(uv[:, 0], (co[:, 0] / co[:, 2] * 8 + 4) / 8, atol=1e-5)
    assert np.allclose(uv[:, 1], 1 - (co[:, 1] / co[:, 2] * 8 + 3) / 6, atol=1e-5)
    # normals face the camera (looking down +z in OpenCV axes = the mesh faces -z)
    normals = np.empty(len(me.polygons) * 3, np.float32)
    me.polygons.foreach_get("normal", normals)
    assert (normals.reshape(-1, 3)[:, 2] < -0.99).all()


def test_images_keep_row_0_at_the_top():
    """numpy row 0 is the top of a photo; Blender's pixel rows start at the bottom."""
    from dels_blender.bridge import objects as bo
    h.fresh()
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[0] = (255, 0, 0)                  # top row red
    img = bo.image_from_rgb("oriented", rgb)
    px = np.empty(4 * 6 * 4, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(4, 6, 4)
    assert np.allclose(px[3, :, :3], (1, 0, 0)) and np.allclose(px[0, :, :3], 0)
    assert (bo.image_to_rgb(img) == rgb).all()
    data = np.arange(24, dtype=np.float32).reshape(4, 6)
    dimg = bo.image_from_data("oriented data", data)
    dimg.pixels.foreach_get(px.ravel())
    assert np.allclose(px.reshape(4, 6, 4)[::-1, :, 0], data)
