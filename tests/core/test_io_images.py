"""Image loading, downscaling with exactly scaled K (pixel centre at 0.5), /8 crop."""
import os

import cv2
import numpy as np
import pytest

from dels_blender.core.errors import DelsError
from dels_blender.core.io.images import (image_size, load_image, load_view_image, prepare_view,
                                         scale_intrinsics)
from dels_blender.core.scene import View

K0 = np.array([[600.0, 0.0, 321.3], [0.0, 590.0, 243.7], [0.0, 0.0, 1.0]])


def _view(path, w=640, h=480, K=K0):
    return View(name=os.path.basename(path), K=K.copy(), cam_from_world=np.eye(4), width=w,
                height=h, image_path=str(path))


def _project(K, X):
    x = K @ X
    return x[:2] / x[2]


def _blob_image(w, h, centre, sigma=6.0):
    """Gaussian blob whose intensity centroid is `centre` in pixel-centre-0.5 coordinates."""
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    g = np.exp(-((u[None, :] - centre[0]) ** 2 + (v[:, None] - centre[1]) ** 2) / (2 * sigma ** 2))
    img = np.round(255 * g).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, axis=2)


def _centroid(img):
    g = img[:, :, 0].astype(np.float64)
    u = np.arange(g.shape[1]) + 0.5
    v = np.arange(g.shape[0]) + 0.5
    return np.array([(g.sum(0) * u).sum(), (g.sum(1) * v).sum()]) / g.sum()


def _write(path, rgb):
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))
    return str(path)


def test_scale_intrinsics_scales_projections_exactly():
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, 2], [1, 1, 5], size=(10, 3))
    for sx, sy in [(0.5, 0.5), (0.78125, 0.78125), (0.3, 0.7), (2.0, 1.5)]:
        K = scale_intrinsics(K0, sx, sy)
        for p in X:
            np.testing.assert_allclose(_project(K, p), _project(K0, p) * [sx, sy], rtol=1e-14)


def test_prepare_view_keeps_a_projected_point_on_its_pixels(tmp_path):
    # a 3D point projected with the camera sits on a blob drawn at that sub-pixel position
    X = np.array([0.21, -0.13, 2.0])
    uv = _project(K0, X)
    path = _write(tmp_path / "blob.png", _blob_image(640, 480, uv))
    v0 = load_view_image(_view(path))
    np.testing.assert_allclose(_centroid(v0.image), uv, atol=0.01)
    for max_size in (500, 320, 203):  # scale 0.78125, 0.5, 0.3171875 (non-integer ratios)
        v = prepare_view(_view(path), max_size)
        assert max(v.width, v.height) <= max_size
        assert v.width % 8 == 0 and v.height % 8 == 0
        assert v.image.shape == (v.height, v.width, 3) and v.image.dtype == np.uint8
        nw = round(640 * max_size / 640)
        nh = round(480 * max_size / 640)
        sx, sy = nw / 640, nh / 480
        np.testing.assert_allclose(v.K[0], K0[0] * sx, rtol=1e-14)
        np.testing.assert_allclose(v.K[1], K0[1] * sy, rtol=1e-14)
        uv_new = _project(v.K, X)
        np.testing.assert_allclose(uv_new, uv * [sx, sy], rtol=1e-14)
        # the resized pixels agree with the new K; a half-pixel-shifted convention would be off
        # by 0.5 (1 - s) px = 0.11 .. 0.34 px here
        np.testing.assert_allclose(_centroid(v.image), uv_new, atol=0.02)


def test_crop_to_multiple_of_8_keeps_K(tmp_path):
    path = _write(tmp_path / "odd.png", np.full((487, 643, 3), 100, np.uint8))
    v = prepare_view(_view(path, 643, 487), 0)
    assert (v.width, v.height) == (640, 480) and v.image.shape == (480, 640, 3)
    np.testing.assert_array_equal(v.K, K0)
    v = prepare_view(_view(path, 643, 487), 5000)  # no downscaling needed
    assert (v.width, v.height) == (640, 480)


def test_file_at_another_resolution_than_the_camera(tmp_path):
    X = np.array([-0.3, 0.2, 3.0])
    K_big = scale_intrinsics(K0, 2.0, 2.0)   # camera solved at 1280x960, file is 640x480
    path = _write(tmp_path / "half.png", _blob_image(640, 480, _project(K0, X)))
    v = load_view_image(_view(path, 1280, 960, K_big))
    assert (v.width, v.height) == (640, 480)
    np.testing.assert_allclose(v.K, K0, rtol=1e-14)
    # different aspect ratio: refused
    with pytest.raises(DelsError, match="aspect"):
        load_view_image(_view(path, 480, 640))


def test_rgb_order_grey_and_formats(tmp_path):
    rgb = np.zeros((16, 24, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    for ext in ("png", "jpg"):
        path = _write(tmp_path / f"red.{ext}", rgb)
        img = load_image(path)
        assert img.shape == (16, 24, 3)
        assert img[..., 0].min() > 240 and img[..., 2].max() < 15
        assert image_size(path) == (24, 16)
    grey = str(tmp_path / "grey.png")
    cv2.imwrite(grey, np.full((16, 24), 77, np.uint8))
    img = load_image(grey)
    assert img.shape == (16, 24, 3) and np.all(img == 77)
    deep = str(tmp_path / "deep.png")
    cv2.imwrite(deep, np.full((16, 24, 3), 50000, np.uint16))
    assert load_image(deep).dtype == np.uint8


def test_image_errors(tmp_path):
    with pytest.raises(DelsError, match="not found"):
        load_image(str(tmp_path / "missing.png"))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not an image")
    with pytest.raises(DelsError, match="cannot decode") as e:
        prepare_view(_view(bad), 640)
    assert str(bad) in str(e.value)
    tiny = _write(tmp_path / "tiny.png", np.zeros((4, 40, 3), np.uint8))
    with pytest.raises(DelsError, match="too small"):
        prepare_view(_view(tiny, 40, 4), 0)
    with pytest.raises(DelsError, match="neither"):
        load_view_image(View(name="x", K=K0, cam_from_world=np.eye(4), width=640, height=480))


def test_in_memory_image_is_checked_and_input_not_modified(tmp_path):
    img = np.zeros((480, 640, 3), np.uint8)
    v = View(name="mem", K=K0.copy(), cam_from_world=np.eye(4), width=640, height=480, image=img)
    p = prepare_view(v, 320)
    assert (p.width, p.height) == (320, 240)
    assert v.width == 640 and v.image is img and np.array_equal(v.K, K0)


def test_real_photo(shared_data):
    root = shared_data("sun3d_room")
    path = os.path.join(root, "images", "frame-000935.png")
    K = np.array([[570.342205, 0, 320.5], [0, 570.342205, 240.5], [0, 0, 1]])
    v = prepare_view(_view(path, 640, 480, K), 320)
    assert (v.width, v.height) == (320, 240)
    np.testing.assert_allclose(v.K, [[285.1711025, 0, 160.25], [0, 285.1711025, 120.25],
                                     [0, 0, 1]])
    assert image_size(path) == (640, 480)
