"""Tests of the core helpers the Blender side uses: depth_to_mesh and the depth colour maps."""
import numpy as np

from dels_blender.core.mesh import depth_to_mesh, remap_uv
from dels_blender.core.depth_colors import colorize_depth, colorize_confidence


def _rig(W=8, H=6):
    K = np.array([[10.0, 0, W / 2], [0, 12.0, H / 2], [0, 0, 1]])
    a = 0.3
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.1, -0.2, 0.5]
    return K, T


def test_plane_reprojects_and_faces_face_camera():
    K, T = _rig()
    depth = np.full((6, 8), 2.0)
    V, F, UV = depth_to_mesh(depth, K, T)
    assert V.shape == (48, 3) and F.shape == (2 * 5 * 7, 3) and UV.shape == (48, 2)
    # project back: every vertex lands on a pixel centre at depth 2
    x = V.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(x[:, 2], 2.0, atol=1e-5)
    uv = x[:, :2] / x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    frac = uv - 0.5
    assert np.allclose(frac, np.round(frac), atol=1e-4)
    # uv (bottom-left origin) agrees with the projection
    assert np.allclose(UV[:, 0] * 8, uv[:, 0], atol=1e-4)
    assert np.allclose((1 - UV[:, 1]) * 6, uv[:, 1], atol=1e-4)
    # normals point towards the camera (negative z in camera axes)
    a, b, c = (x[F[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    assert (n[:, 2] < 0).all()


def test_discontinuities_and_holes_are_cut():
    K, T = _rig()
    depth = np.full((6, 8), 2.0)
    depth[:, 4:] = 3.0          # a step: no triangle may bridge columns 3 and 4
    depth[0, 0] = 0.0           # a hole
    V, F, _ = depth_to_mesh(depth, K, T, max_rel_jump=0.05)
    z = (V.astype(np.float64) @ T[:3, :3].T + T[:3, 3])[:, 2]
    zf = z[F]
    assert np.all(zf.max(1) / zf.min(1) <= 1.05 + 1e-6)
    assert len(V) == 47
    # left block 6x4 pixels: 5*3*2 triangles minus the one using the hole; right block 5*3*2
    assert len(F) == 29 + 30
    V2, F2, _ = depth_to_mesh(depth, K, T, max_rel_jump=1.0)
    assert len(F2) == 2 * 5 * 7 - 1


def test_empty_and_large_is_fast():
    K, T = _rig()
    V, F, UV = depth_to_mesh(np.zeros((6, 8)), K, T)
    assert V.shape == (0, 3) and F.shape == (0, 3)
    import time
    d = np.random.default_rng(0).uniform(1.0, 1.01, (1000, 1000))
    t = time.time()
    V, F, UV = depth_to_mesh(d, K, T)
    assert len(F) == 2 * 999 * 999
    assert time.time() - t < 5.0


def test_colormaps():
    d = np.array([[0.0, 1.0], [2.0, 4.0]])
    c = colorize_depth(d)
    assert c.dtype == np.uint8 and c.shape == (2, 2, 3)
    assert (c[0, 0] == 0).all()
    assert c[0, 1, 0] > c[0, 1, 2]       # near: warm
    assert c[1, 1, 2] > c[1, 1, 0]       # far: cool
    assert colorize_depth(np.zeros((3, 3))).max() == 0
    k = colorize_confidence(np.array([[0.0, 1.0]]))
    assert k.shape == (1, 2, 3) and k[0, 1, 0] > k[0, 0, 0]


def test_remap_uv_to_the_full_photo():
    K, T = _rig(W=80, H=60)
    Ks = np.diag([0.5, 0.5, 1.0]) @ K          # half size 40 x 30, cropped to 40 x 24
    depth = np.full((24, 40), 2.0)
    V, F, UV = depth_to_mesh(depth, Ks, T)
    uv = remap_uv(UV, Ks, (40, 24), K, (80, 60))
    x = V.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    p = x[:, :2] / x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    assert np.allclose(uv[:, 0] * 80, p[:, 0], atol=1e-3)
    assert np.allclose((1 - uv[:, 1]) * 60, p[:, 1], atol=1e-3)
