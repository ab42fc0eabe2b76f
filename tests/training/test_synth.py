"""Tests of the synthetic multi-view generator (training/synth.py): determinism, exact and
view-consistent depth, photo-consistency, camera conventions, scale range, splits, and the
COLMAP writer (round trip through pycolmap)."""
import math
import os

import cv2
import numpy as np
import pytest

from training import synth
from training.synth import (VALIDATION_SEEDS, TRAIN_SEEDS, iter_scenes, look_at, make_scene,
                            write_scene_colmap)

from ._geom import bilinear_image, reproject


@pytest.fixture(scope="module")
def scenes():
    """A few scenes shared by the tests (rooms and outdoor ones)."""
    return {s: make_scene(s) for s in (0, 4, 7, 12)}


def test_fields_and_types(scenes):
    s = scenes[0]
    assert s.num_views == 5 and len(s.views) == 5
    for v in s.views:
        assert v.image.shape == (128, 160, 3) and v.image.dtype == np.uint8
        assert v.depth.shape == (128, 160) and v.depth.dtype == np.float32
        assert v.K.shape == (3, 3) and v.K.dtype == np.float64
        assert v.cam_from_world.shape == (4, 4) and v.cam_from_world.dtype == np.float64
        R = v.cam_from_world[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert np.allclose(v.cam_from_world[3], [0, 0, 0, 1])
        # a closed background: every pixel has a depth
        assert (v.depth > 0).all() and np.isfinite(v.depth).all()
    assert s.images.shape == (5, 128, 160, 3) and s.depths.shape == (5, 128, 160)
    assert s.Ks.shape == (5, 3, 3) and s.cam_from_worlds.shape == (5, 4, 4)
    assert s.overlap[0] == 1.0


def test_deterministic():
    a = make_scene(123, num_views=3, width=96, height=64)
    b = make_scene(123, num_views=3, width=96, height=64)
    for va, vb in zip(a.views, b.views):
        assert np.array_equal(va.image, vb.image)
        assert np.array_equal(va.depth, vb.depth)
        assert np.array_equal(va.K, vb.K)
        assert np.array_equal(va.cam_from_world, vb.cam_from_world)
    assert a.scale == b.scale and a.info == b.info
    c = make_scene(124, num_views=3, width=96, height=64)
    assert not np.array_equal(a.views[0].depth, c.views[0].depth)


def test_texture_override_changes_the_images_alone():
    """A marker render (texture_override) is the same scene: the same depth, cameras and sky; an identity
    override gives the very same images."""
    plain = make_scene(123, num_views=3, width=96, height=64)
    same = make_scene(123, num_views=3, width=96, height=64, texture_override=lambda kind, tex: tex)
    grey = make_scene(123, num_views=3, width=96, height=64, texture_override=lambda kind, tex: np.full_like(tex, 0.5))
    for p, s, g in zip(plain.views, same.views, grey.views):
        assert np.array_equal(p.image, s.image)
        for v in (s, g):
            assert np.array_equal(p.depth, v.depth) and np.array_equal(p.K, v.K)
            assert np.array_equal(p.cam_from_world, v.cam_from_world) and np.array_equal(p.sky, v.sky)
        assert not np.array_equal(p.image, g.image)
    assert plain.info == grey.info


@pytest.mark.parametrize("seed", [0, 4, 7, 12])
def test_depth_consistent_between_views(scenes, seed):
    """View-0 pixels reprojected into each source agree with the source's depth where visible;
    almost none lands in front of what the source sees (that would be an inconsistency)."""
    s = scenes[seed]
    for k in range(1, s.num_views):
        r = reproject(s, k)
        m = r["inside"] & r["smooth"]
        rel = (r["z_proj"][m] - r["d_k"][m]) / r["d_k"][m]
        consistent = np.abs(rel) < 0.005
        in_front = rel < -0.005  # the source would see through the reference's surface
        assert consistent.mean() > 0.6, (k, consistent.mean())
        assert in_front.mean() < 0.02, (k, in_front.mean())
        # where consistent the agreement is much better than the threshold
        assert np.median(np.abs(rel[consistent])) < 1e-3
        # and the source really overlaps the reference
        assert consistent.sum() > 0.25 * s.width * s.height


@pytest.mark.parametrize("seed", [0, 12])
def test_photo_consistent(scenes, seed):
    """Colours of consistent pixels, warped from a source into the reference, correlate."""
    s = scenes[seed]
    for k in range(1, s.num_views):
        r = reproject(s, k)
        m = r["inside"] & r["smooth"]
        rel = (r["z_proj"] - r["d_k"]) / np.where(r["d_k"] > 0, r["d_k"], 1)
        m &= np.abs(rel) < 0.005
        g0 = s.views[0].image.astype(float).mean(-1)[r["ys"], r["xs"]][m]
        gk = bilinear_image(s.views[k].image, r).mean(-1)[m]
        assert np.corrcoef(g0, gk)[0, 1] > 0.8
        # and a random warp does not correlate
        rng = np.random.default_rng(0)
        assert abs(np.corrcoef(g0, rng.permutation(gk))[0, 1]) < 0.2


def test_look_at_axes():
    """OpenCV axes: x right, y down, z forward (world z up)."""
    T = look_at([0, 0, 0], [1, 0, 0])
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])

    def proj(X):
        q = T[:3, :3] @ np.asarray(X, float) + T[:3, 3]
        p = K @ q
        return p[:2] / p[2], q[2]

    (u, v), z = proj([5, 0, 0])
    assert np.allclose([u, v, z], [50, 40, 5])
    (u, v), _ = proj([5, -1, 0])  # world -y is to the right when looking along +x with z up
    assert u > 50 and abs(v - 40) < 1e-9
    (u, v), _ = proj([5, 0, 1])  # up in the world is up in the image (smaller v)
    assert v < 40 and abs(u - 50) < 1e-9
    Tr = look_at([0, 0, 0], [1, 0, 0], roll=math.pi / 2)
    q = Tr[:3, :3] @ np.array([5.0, 0, 1])
    assert abs(abs(q[0]) - 1) < 1e-9 and abs(q[1]) < 1e-9  # rolled by 90 degrees: world up is along image x


def _single_object_world(prim):
    tex = synth._mipmaps(np.full((16, 16, 3), 0.5, np.float32))
    return synth._World(prims=[prim], textures=[tex], ambient=np.ones(3), dir_lights=[], point_lights=[])


def _mat():
    return synth._Material(tex=0, scale=1.0, rot=np.eye(2), offset=np.zeros(2), tint=np.ones(3, np.float32))


def test_pixel_centre_convention_and_exact_depth():
    """Pixel (i, j) is the ray through (i + 0.5, j + 0.5): a sphere on the optical axis and a
    fronto-parallel plane render their analytic depths."""
    W, H = 41, 31
    K = np.array([[50.0, 0, 20.5], [0, 50.0, 15.5], [0, 0, 1]])  # principal point = centre of pixel (20, 15)
    T = look_at([0, 0, 0], [0, 0, 10.0], up=(0, -1, 0))  # looks along world +z, image y = world y
    assert np.allclose(T[:3, :3], np.eye(3))
    D, r = 10.0, 2.0
    sphere = synth._Sphere(np.eye(3), np.full(3, r), np.array([0, 0, D]), _mat())
    _, z, _ = synth._render(_single_object_world(sphere), K, T, W, H)
    assert abs(z[15, 20] - (D - r)) < 1e-9
    assert z[0, 0] == 0  # corner rays miss the sphere: no surface
    # an off-axis pixel: ray through (i + 0.5, j + 0.5)
    i, j = 24, 13
    d = np.array([(i + 0.5 - 20.5) / 50, (j + 0.5 - 15.5) / 50, 1.0])
    a, b, c = d @ d, -D * d[2], D * D - r * r
    t = (-b - math.sqrt(b * b - a * c)) / a
    assert abs(z[j, i] - t) < 1e-9  # t is the depth because d_z = 1
    plane = synth._Rect(np.eye(3), np.array([100.0, 100.0, 1.0]), np.array([0, 0, 7.0]), _mat())
    _, z, _ = synth._render(_single_object_world(plane), K, T, W, H)
    assert np.allclose(z, 7.0, atol=1e-12)


def test_known_point_projects_to_pixel(scenes):
    """A pixel of view 0 back-projected with its depth and projected into the same and into
    another view lands where K and cam_from_world say."""
    s = scenes[4]
    v0 = s.views[0]
    j, i = 50, 70
    z = float(v0.depth[j, i])
    Xc = np.linalg.inv(v0.K) @ np.array([i + 0.5, j + 0.5, 1.0]) * z
    Xw = np.linalg.inv(v0.cam_from_world) @ np.append(Xc, 1)
    q = (v0.cam_from_world @ Xw)[:3]
    uv = (v0.K @ q)[:2] / q[2]
    assert np.allclose(uv, [i + 0.5, j + 0.5]) and abs(q[2] - z) < 1e-9
    assert np.allclose(v0.projection_center(), np.linalg.inv(v0.cam_from_world)[:3, 3])


def test_scale_range():
    """Reference depths (but the sky dome's) lie in [0.3, 500] m and scenes span a wide range of
    scales."""
    medians = []
    for seed in range(200, 230):
        s = make_scene(seed, num_views=1, width=48, height=32, photometric=False)
        z = s.views[0].depth[~s.views[0].sky]
        assert z.min() >= 0.3 * (1 - 1e-6) and z.max() <= 500 * (1 + 1e-6)
        medians.append(np.median(z))
    assert max(medians) / min(medians) > 30


def test_overlap_and_variety():
    kinds, bgs, rigs = set(), set(), set()
    for seed in range(20, 32):
        s = make_scene(seed, num_views=3, width=64, height=48, photometric=False)
        assert (s.overlap[1:] > 0.3).all(), s.overlap
        kinds.update(s.info["objects"])
        bgs.add(s.info["background"])
        rigs.add(s.info["rig"])
        fx = s.Ks[:, 0, 0] / s.width
        assert ((fx > 0.45) & (fx < 2.05)).all()
    assert {"box", "sphere", "cylinder", "rod"} <= kinds
    assert bgs == {"room", "outdoor"}


def test_splits():
    assert VALIDATION_SEEDS[0] >= TRAIN_SEEDS[-1] + 1
    assert not set(range(TRAIN_SEEDS[-1] - 5, TRAIN_SEEDS[-1] + 1)) & set(VALIDATION_SEEDS)
    tr = list(iter_scenes(3, 2, split="train", num_views=2, width=32, height=24))
    va = list(iter_scenes(0, 2, split="val", num_views=2, width=32, height=24))
    assert [s.seed for s in tr] == [3, 4]
    assert [s.seed for s in va] == [VALIDATION_SEEDS[0], VALIDATION_SEEDS[1]]
    assert all(s.info["split"] == "val" for s in va) and all(s.info["split"] == "train" for s in tr)
    with pytest.raises(IndexError):
        next(iter_scenes(len(TRAIN_SEEDS), 1, split="train"))


def _quat_to_rot(q):
    return synth._quat_to_rot(np.asarray(q, float))


def test_quaternion_round_trip():
    rng = np.random.default_rng(5)
    for _ in range(50):
        R = synth._random_rotation(rng)
        q = synth._rot_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(_quat_to_rot(q), R, atol=1e-12)


def test_colmap_round_trip(tmp_path, scenes):
    pycolmap = pytest.importorskip("pycolmap")
    s = scenes[7]
    out = write_scene_colmap(s, str(tmp_path / "scene"), num_points=300)
    rec = pycolmap.Reconstruction(os.path.join(out, "sparse"))
    assert len(rec.images) == s.num_views and len(rec.cameras) == s.num_views
    by_name = {im.name: im for im in rec.images.values()}
    for v in s.views:
        im = by_name[v.name]
        cam = rec.cameras[im.camera_id]
        assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (v.width, v.height)
        assert np.allclose(cam.calibration_matrix(), v.K, atol=1e-9)
        T = im.cam_from_world()
        T = T() if callable(T) else T
        M = np.vstack([T.matrix(), [0, 0, 0, 1]])
        assert np.allclose(M, v.cam_from_world, atol=1e-9)
        img = cv2.imread(os.path.join(out, "images", v.name))[..., ::-1]
        assert np.array_equal(img, v.image)
        d = np.load(os.path.join(out, "depth_gt", os.path.splitext(v.name)[0] + ".npy"))
        assert d.dtype == np.float32 and np.array_equal(d, v.depth)
    assert len(rec.points3D) > 150
    views = {v.name: v for v in s.views}
    n_obs = 0
    for pid, p in rec.points3D.items():
        assert p.track.length() >= 2
        for el in p.track.elements:
            im = rec.images[el.image_id]
            v = views[im.name]
            p2 = im.points2D[el.point2D_idx]
            assert p2.point3D_id == pid
            q = v.cam_from_world[:3, :3] @ p.xyz + v.cam_from_world[:3, 3]
            uv = (v.K @ q)[:2] / q[2]
            assert np.allclose(uv, p2.xy, atol=1e-4)  # observation = projection
            # visible: the point agrees with that view's depth map (nearest pixel, 1 %)
            dz = v.depth[int(uv[1]), int(uv[0])]
            assert abs(q[2] - dz) <= 0.01 * dz + 1e-9
            n_obs += 1
    assert n_obs > 2 * len(rec.points3D)


def test_cli_writes_scene_and_preview(tmp_path):
    out = str(tmp_path / "cli")
    rc = synth.main(["--out", out, "--seed", "5", "--views", "3", "--width", "80", "--height", "60",
                     "--points", "50", "--preview"])
    assert rc == 0
    for f in ("sparse/cameras.txt", "sparse/images.txt", "sparse/points3D.txt", "images/view_000.png",
              "depth_gt/view_002.npy", "preview.png"):
        assert os.path.exists(os.path.join(out, f)), f
    prev = cv2.imread(os.path.join(out, "preview.png"))
    assert prev.shape == (120, 240, 3)


def test_remap_points_beyond_opencvs_row_limit():
    """cv2.remap refuses maps of SHRT_MAX rows or more; large renders march more points than 512
    columns x 32767 rows, so the sampler cuts them into pieces and must give the same values."""
    rng = np.random.default_rng(0)
    grid = rng.random((9, 9)).astype(np.float32)
    M = 512 * 33000 + 7
    x = np.full(M, 3.25, np.float32)
    y = np.full(M, 5.5, np.float32)
    x[-7:] = rng.uniform(0, 8, 7)
    y[-7:] = rng.uniform(0, 8, 7)
    out = synth._remap_points(grid, x, y, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    assert out.shape == (M,)
    direct = cv2.remap(grid, x[-7:].reshape(1, 7), y[-7:].reshape(1, 7), cv2.INTER_LINEAR)[0]
    assert np.allclose(out[-7:], direct) and np.allclose(out[:5], out[0])
    tex = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    assert synth._sample_level(tex, x[-7:], y[-7:]).shape == (7, 3)
