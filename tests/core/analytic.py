"""Analytic two-camera scenes (planes) with exact depth, for geometry and search tests."""
from __future__ import annotations

import numpy as np
import torch


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """cam_from_world [4, 4] (OpenCV axes) for a camera at center looking at target."""
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def intrinsics(W, H, f=None):
    f = f or 0.9 * W
    return np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])


def plane_depth(K, cam_from_world, H, W, n_world, d_world):
    """Depth map of the plane n.X = d seen by the camera (0 where the ray misses or hits behind)."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    n_c = R @ n_world
    d_c = d_world + n_c @ t  # plane in camera frame: n_c . X = d_c
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    den = n_c @ rays
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = d_c / den
    depth[~np.isfinite(depth) | (depth <= 0)] = 0
    return depth.reshape(H, W)


def torch_batch(*arrays):
    return [torch.as_tensor(np.asarray(a), dtype=torch.float32).unsqueeze(0) for a in arrays]
