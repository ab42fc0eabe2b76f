"""Helpers for the synthetic-data tests: reprojection of a reference view into a source."""
import numpy as np
import cv2


def reproject(scene, k, stride=1):
    """Project view-0 pixels (with view-0 depth) into view k.

    Returns dict with z_proj (depth in view k of the reference points), u, v (pixel coordinates
    in view k, pixel-centre convention), inside mask, d_k (view k's depth bilinearly sampled at
    (u, v)), smooth (the 2x2 neighbourhood of view k's depth has no discontinuity), ys, xs.
    """
    v0, vk = scene.views[0], scene.views[k]
    H, W = v0.depth.shape
    ys, xs = np.mgrid[0:H:stride, 0:W:stride]
    ys, xs = ys.ravel(), xs.ravel()
    z = v0.depth[ys, xs].astype(np.float64)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))], 0)
    pc = (np.linalg.inv(v0.K) @ pix) * z
    T = vk.cam_from_world @ np.linalg.inv(v0.cam_from_world)
    q = T[:3, :3] @ pc + T[:3, 3:4]
    zp = q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (vk.K @ q)[:2] / zp
    u, v = uv
    Hk, Wk = vk.depth.shape
    # bilinear needs the 4 neighbours' centres around (u, v): x in [0.5, W - 0.5]
    inside = (z > 0) & (zp > 0) & (u >= 0.5) & (u <= Wk - 0.5) & (v >= 0.5) & (v <= Hk - 0.5)
    x = np.nan_to_num(u) - 0.5
    y = np.nan_to_num(v) - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, Wk - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, Hk - 2)
    fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    D = vk.depth.astype(np.float64)
    n4 = np.stack([D[y0, x0], D[y0, x0 + 1], D[y0 + 1, x0], D[y0 + 1, x0 + 1]])
    dk = (n4[0] * (1 - fx) * (1 - fy) + n4[1] * fx * (1 - fy) + n4[2] * (1 - fx) * fy + n4[3] * fx * fy)
    with np.errstate(divide="ignore", invalid="ignore"):
        smooth = (n4.min(0) > 0) & (n4.max(0) / n4.min(0) < 1.03)
    return dict(z_proj=zp, u=u, v=v, inside=inside, d_k=dk, smooth=smooth, ys=ys, xs=xs,
                x0=x0, y0=y0, fx=fx, fy=fy)


def bilinear_image(img, r):
    I = img.astype(np.float64)
    x0, y0, fx, fy = r["x0"], r["y0"], r["fx"][:, None], r["fy"][:, None]
    return (I[y0, x0] * (1 - fx) * (1 - fy) + I[y0, x0 + 1] * fx * (1 - fy)
            + I[y0 + 1, x0] * (1 - fx) * fy + I[y0 + 1, x0 + 1] * fx * fy)
