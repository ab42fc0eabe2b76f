"""COLMAP reader/writer through real pycolmap on real files."""
import os
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from dels_blender.core.errors import DelsError
from dels_blender.core.io.colmap import read_colmap, rotmat_to_qvec, write_colmap_text
from dels_blender.core.scene import Scene


def _sun3d(shared_data):
    root = shared_data("sun3d_room")
    return root, read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))


def test_read_sun3d_text_model(shared_data):
    root, scene = _sun3d(shared_data)
    assert len(scene.views) == 51
    v = scene.views[0]
    assert v.name == "frame-000935.png" and (v.width, v.height) == (640, 480)
    np.testing.assert_allclose(v.K, [[570.342205, 0, 320.5], [0, 570.342205, 240.5], [0, 0, 1]])
    assert os.path.isfile(v.image_path)
    assert v.cam_from_world.shape == (4, 4) and np.allclose(v.cam_from_world[3], [0, 0, 0, 1])
    assert sum(len(w.point_ids) for w in scene.views) == 4779  # the model's observations
    # our K and cam_from_world project like pycolmap does, onto the stored observations
    rec = pycolmap.Reconstruction(os.path.join(root, "sparse"))
    for im in list(rec.images.values())[:5]:
        w = scene.view(im.name)
        obs = {p.point3D_id: np.asarray(p.xy) for p in im.points2D if p.has_point3D()}
        assert set(obs) == set(int(i) for i in w.point_ids)
        Xc = w.points3D @ w.R.T + w.t
        assert np.all(Xc[:, 2] > 0)
        uv = (Xc @ w.K.T)[:, :2] / Xc[:, 2:]
        ref = np.stack([obs[int(i)] for i in w.point_ids])
        assert np.median(np.linalg.norm(uv - ref, axis=1)) < 1.0  # 0.3 px observation noise
        np.testing.assert_allclose(uv[0], im.project_point(w.points3D[0]), atol=1e-6)


def test_round_trip_text_and_binary(shared_data, tmp_path):
    root, scene = _sun3d(shared_data)
    images = os.path.join(root, "images")
    write_colmap_text(scene, str(tmp_path / "txt"))
    back = read_colmap(str(tmp_path / "txt"), images)
    # binary, found in the usual '0/' subfolder
    pycolmap.Reconstruction(str(tmp_path / "txt")).write_binary(
        str(_mkdir(tmp_path / "bin" / "0")))
    assert os.path.isfile(tmp_path / "bin" / "0" / "cameras.bin")
    back_bin = read_colmap(str(tmp_path / "bin"), images)
    for b in (back, back_bin):
        assert b.names() == scene.names()
        for v, w in zip(scene.views, b.views):
            np.testing.assert_allclose(w.K, v.K, rtol=1e-12)
            # the data's quaternions carry 10 digits, so its R is orthonormal to ~1e-10 only
            np.testing.assert_allclose(w.cam_from_world, v.cam_from_world, atol=1e-8)
            assert (w.width, w.height) == (v.width, v.height)
            np.testing.assert_array_equal(w.point_ids, v.point_ids)
            np.testing.assert_allclose(w.points3D, v.points3D, atol=1e-12)


def _sample(img, uv):
    """Bilinear samples of a grey image at pixel-centre-0.5 coordinates uv [P, 2]."""
    m = (uv - 0.5).astype(np.float32)[:, None, :]
    return cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()


def _mkdir(p):
    os.makedirs(p, exist_ok=True)
    return p


def test_rotmat_to_qvec_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
        q2 = rotmat_to_qvec(R)
        assert q2[0] >= 0
        np.testing.assert_allclose(q2, q * np.sign(q[0]), atol=1e-12)


def _temple_two_views(shared_data, tmp_path, model_line_fn):
    root = shared_data("middlebury_temple_ring")
    images = os.path.join(root, "images")
    scene = read_colmap(os.path.join(root, "sparse"), images)
    sub = Scene(views=scene.views[:2])
    sparse = tmp_path / "sparse"
    write_colmap_text(sub, str(sparse))
    lines = (sparse / "cameras.txt").read_text().splitlines()
    lines = [ln if ln.startswith("#") else model_line_fn(ln) for ln in lines]
    (sparse / "cameras.txt").write_text("\n".join(lines) + "\n")
    return sub, str(sparse), images


def test_opencv_without_distortion_is_used_directly(shared_data, tmp_path):
    sub, sparse, images = _temple_two_views(
        shared_data, tmp_path, lambda ln: ln.replace("PINHOLE", "OPENCV") + " 0 0 0 0")
    scene = read_colmap(sparse, images, undistort_dir=str(tmp_path / "und"))
    assert not os.path.exists(tmp_path / "und")
    assert scene.views[0].image_path == os.path.join(images, sub.views[0].name)
    np.testing.assert_allclose(scene.views[0].K, sub.views[0].K)


def test_distorted_model_is_undistorted_and_cached(shared_data, tmp_path):
    sub, sparse, images = _temple_two_views(
        shared_data, tmp_path, lambda ln: ln.replace("PINHOLE", "OPENCV") + " -0.5 0 0 0")
    und = str(tmp_path / "und")
    scene = read_colmap(sparse, images, undistort_dir=und)
    rec = pycolmap.Reconstruction(os.path.join(und, "sparse"))
    orig = pycolmap.Reconstruction(sparse)
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    for v, w in zip(sub.views, scene.views):
        assert w.image_path == os.path.join(und, "images", v.name) and os.path.isfile(w.image_path)
        np.testing.assert_allclose(w.cam_from_world, v.cam_from_world, atol=1e-9)
        assert w.K[0, 1] == 0 and w.K[0, 0] > 0
        # the undistorted pixels at K's projection show what the distorted image shows at the
        # distorted camera's projection of the same directions
        dist_cam = orig.cameras[orig.find_image_with_name(v.name).camera_id]
        xs, ys = np.meshgrid(np.linspace(-0.18, 0.18, 50), np.linspace(-0.14, 0.14, 40))
        dirs = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
        p_dist = np.asarray(dist_cam.img_from_cam(dirs))
        p_und = (dirs @ w.K.T)[:, :2]
        a = _sample(cv2.imread(v.image_path, cv2.IMREAD_GRAYSCALE), p_dist)
        b = _sample(cv2.imread(w.image_path, cv2.IMREAD_GRAYSCALE), p_und)
        wrong = _sample(cv2.imread(w.image_path, cv2.IMREAD_GRAYSCALE), p_dist)
        assert np.corrcoef(a, b)[0, 1] > 0.97
        assert np.abs(a - b).mean() < 0.5 * np.abs(a - wrong).mean()
    mtime = os.stat(scene.views[0].image_path).st_mtime_ns
    again = read_colmap(sparse, images, undistort_dir=und)   # reuses the cached undistortion
    assert os.stat(again.views[0].image_path).st_mtime_ns == mtime
    np.testing.assert_allclose(again.views[0].K, scene.views[0].K)


def test_errors_are_one_line(shared_data, tmp_path):
    root = shared_data("sun3d_room")
    images = os.path.join(root, "images")

    def err(*args, **kw):
        with pytest.raises(DelsError) as e:
            read_colmap(*args, **kw)
        msg = str(e.value)
        assert "\n" not in msg
        return msg

    assert "not found" in err(str(tmp_path / "nope"), images)
    _mkdir(tmp_path / "empty_dir")
    assert "no COLMAP model" in err(str(tmp_path / "empty_dir"), images)
    assert "image folder not found" in err(os.path.join(root, "sparse"), str(tmp_path / "noimg"))

    # empty model: cameras but no images
    empty = _mkdir(tmp_path / "empty")
    (empty / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    (empty / "images.txt").write_text("")
    (empty / "points3D.txt").write_text("")
    assert "no registered images" in err(str(empty), images)

    # unknown camera model
    bad = _mkdir(tmp_path / "badcam")
    shutil.copy(empty / "images.txt", bad / "images.txt")
    shutil.copy(empty / "points3D.txt", bad / "points3D.txt")
    (bad / "cameras.txt").write_text("# comment\n1 FOO 640 480 500 320 240\n")
    assert "unknown camera model 'FOO'" in err(str(bad), images)

    # spherical camera: refused by name
    eq = _mkdir(tmp_path / "equirect")
    (eq / "cameras.txt").write_text("1 EQUIRECTANGULAR 640 480 640 480\n")
    (eq / "images.txt").write_text("1 1 0 0 0 0 0 0 1 frame-000935.png\n\n")
    (eq / "points3D.txt").write_text("")
    assert "EQUIRECTANGULAR" in err(str(eq), images)

    # corrupt model file
    corrupt = _mkdir(tmp_path / "corrupt")
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        shutil.copy(os.path.join(root, "sparse", f), corrupt / f)
    (corrupt / "images.txt").write_text("1 garbage\n\n")
    assert "cannot read COLMAP model" in err(str(corrupt), images)

    # missing image file: the message names it
    few = _mkdir(tmp_path / "few_images")
    shutil.copy(os.path.join(images, "frame-000935.png"), few / "frame-000935.png")
    msg = err(os.path.join(root, "sparse"), str(few))
    assert "image not found" in msg and "frame-000936.png" in msg
