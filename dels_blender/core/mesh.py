"""Triangulate a depth map into a mesh that cuts depth discontinuities (pure numpy)."""
from __future__ import annotations

import numpy as np


def depth_to_mesh(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                  max_rel_jump: float = 0.05):
    """Back-project a depth map to a triangle mesh in world coordinates.

    depth: [H, W] float, z along the camera axis, 0 (or non-finite) where there is no estimate.
    K: [3, 3] intrinsics of that depth map (pixel centres at i + 0.5, COLMAP's convention).
    cam_from_world: [4, 4] OpenCV axes (x right, y down, z forward).
    max_rel_jump: a triangle is kept only if max(z) / min(z) - 1 <= max_rel_jump over its
        three corners, so depth discontinuities (object silhouettes) are cut, not bridged.

    Every 2x2 block of pixels gives up to two triangles (TL, BL, TR) and (TR, BL, BR), wound
    counter-clockwise as seen from the camera, so face normals point towards the camera.

    Returns (vertices [V, 3] float32 world, faces [F, 3] int32 indices into vertices,
    uv [V, 2] float32 texture coordinates of the vertices in the photo, origin at the bottom-left
    corner as in Blender/OpenGL: u = (col + 0.5) / W, v = 1 - (row + 0.5) / H). Only vertices
    used by at least one face are returned.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam_from_world, dtype=np.float64)
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 2), np.float32))
    if H < 2 or W < 2:
        return empty
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    valid = d > 0

    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    tl, tr = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    bl, br = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([tl, bl, tr], 1), np.stack([tr, bl, br], 1)], 0)  # [2Q, 3]

    flat = d.ravel()
    z = flat[tris]                                                     # [2Q, 3]
    ok = (z > 0).all(1)
    zmin = np.where(ok, z.min(1), 1.0)
    ok &= z.max(1) <= zmin * (1.0 + max_rel_jump)
    tris = tris[ok]
    if len(tris) == 0:
        return empty

    used = np.zeros(H * W, bool)
    used[tris.ravel()] = True
    used &= valid.ravel()
    remap = np.full(H * W, -1, np.int64)
    vid = np.nonzero(used)[0]
    remap[vid] = np.arange(len(vid))
    faces = remap[tris].astype(np.int32)

    rows, cols = np.divmod(vid, W)
    u = cols + 0.5
    v = rows + 0.5
    zz = flat[vid]
    x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * zz, (v - K[1, 2]) / K[1, 1] * zz, zz], 1)
    # account for skew K[0, 1] if present
    if K[0, 1] != 0:
        x_cam[:, 0] = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0] * zz
    R, t = T[:3, :3], T[:3, 3]
    xyz = (x_cam - t) @ R                                               # R^T (x - t)
    uv = np.stack([u / W, 1.0 - v / H], 1)
    return xyz.astype(np.float32), faces, uv.astype(np.float32)


def remap_uv(uv: np.ndarray, K: np.ndarray, size: tuple[int, int], K_photo: np.ndarray,
             size_photo: tuple[int, int]) -> np.ndarray:
    """Texture coordinates of a depth map of size (W, H) with intrinsics K, moved to another
    image of the same camera, e.g. the full-size photo when the depth map was computed on a
    resized and cropped copy (K_photo at size_photo). Same bottom-left origin as depth_to_mesh.

    uv [V, 2] -> [V, 2] float32; exact for any scaling and crop (both are pinhole maps)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    Kp = np.asarray(K_photo, dtype=np.float64)
    W, H = size
    Wp, Hp = size_photo
    px = uv[:, 0] * W
    py = (1.0 - uv[:, 1]) * H
    xn = (px - K[0, 2]) / K[0, 0]
    yn = (py - K[1, 2]) / K[1, 1]
    return np.stack([(xn * Kp[0, 0] + Kp[0, 2]) / Wp,
                     1.0 - (yn * Kp[1, 1] + Kp[1, 2]) / Hp], 1).astype(np.float32)
