"""Training pairs from synthetic scenes: reference + source images, cameras, ground-truth depth per
level and the mask of pixels whose true point is visible in the source."""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F


def level_depths(depth: torch.Tensor) -> list[torch.Tensor]:
    """Ground truth [B, H, W] at levels 0, 1, 2. A coarse pixel takes the depth of its block when the
    block is smooth (max/min < 1.03) and 0 (unknown) across depth edges."""
    out = [depth]
    d = depth.unsqueeze(1)
    for j in (1, 2):
        s = 2 ** j
        big = torch.where(d > 0, d, torch.full_like(d, 1e30))
        mn = -F.max_pool2d(-big, s)
        mx = F.max_pool2d(d, s)
        mean = F.avg_pool2d(d, s)
        ok = (mn < 1e29) & (mx <= mn * 1.03)
        out.append(torch.where(ok, mean, torch.zeros_like(mean))[:, 0])
    return out


def pixel_rays(K: np.ndarray, H: int, W: int) -> np.ndarray:
    """[3, H*W] camera rays (z = 1) through the pixel centres (u + 0.5, v + 0.5), row-major."""
    v, u = np.mgrid[0:H, 0:W] + 0.5
    return np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])


def visibility(depth_ref: np.ndarray, K_ref: np.ndarray, T_ref: np.ndarray,
               depth_src: np.ndarray, K_src: np.ndarray, T_src: np.ndarray, tol: float = 0.01) -> np.ndarray:
    """[H, W] bool: the reference pixel's true point lands inside the source and is not occluded."""
    H, W = depth_ref.shape
    P = pixel_rays(K_ref, H, W) * depth_ref.ravel()
    rel = T_src @ np.linalg.inv(T_ref)
    Q = rel[:3, :3] @ P + rel[:3, 3:]
    z = Q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (K_src @ Q)[:2] / z
    Hs, Ws = depth_src.shape
    ui = np.floor(uv[0]).astype(np.int64)
    vi = np.floor(uv[1]).astype(np.int64)
    inside = (z > 0) & (ui >= 0) & (ui < Ws) & (vi >= 0) & (vi < Hs) & (depth_ref.ravel() > 0)
    ds = np.zeros(H * W)
    ds[inside] = depth_src[vi[inside], ui[inside]]
    vis = inside & (np.abs(ds - z) <= tol * np.maximum(z, 1e-12))
    return vis.reshape(H, W)


def match_depth(depth_ref: np.ndarray, K_ref: np.ndarray, T_ref: np.ndarray, K_src: np.ndarray,
                T_true: np.ndarray, T_given: np.ndarray) -> np.ndarray:
    """[H, W] depth along each reference ray whose projection through the source camera T_given
    is closest to where the true point appears (its projection through T_true): the depth a
    perfect matcher reports when the source's pose is off (the along-line part of the error cannot
    be seen in the images; the across-line part is what the network must tolerate). 0 where the
    true depth is 0 or the answer is not in front of the reference."""
    H, W = depth_ref.shape
    z = depth_ref.ravel().astype(np.float64)
    rays = pixel_rays(K_ref, H, W)
    Tinv = np.linalg.inv(T_ref)
    m_h = K_src @ ((T_true @ Tinv)[:3, :3] @ (rays * z) + (T_true @ Tinv)[:3, 3:])
    rel = T_given @ Tinv
    A = K_src @ (rel[:3, :3] @ rays)                 # the given camera's homogeneous point: d A + B
    B = np.broadcast_to(K_src @ rel[:3, 3:], A.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = m_h[:2] / m_h[2]
        p = (z * A[:2] + B[:2]) / (z * A[2] + B[2])
        # the image line is straight, its direction A_xy B_z - A_z B_xy (the same for every d)
        dirn = A[:2] * B[2] - A[2] * B[:2]
        dirn = dirn / np.linalg.norm(dirn, axis=0)
        f = p + ((m - p) * dirn).sum(0) * dirn       # foot of the true match on the given line
        # f (d A_z + B_z) = d A_xy + B_xy, read along the line's direction
        d = ((B[:2] - f * B[2]) * dirn).sum(0) / ((f * A[2] - A[:2]) * dirn).sum(0)
    ok = (z > 0) & np.isfinite(d) & (d > 0) & (m_h[2] > 0)
    return np.where(ok, d, 0.0).reshape(H, W).astype(np.float32)


def pixel_start(depth: np.ndarray, d0: float, rng: np.random.Generator) -> np.ndarray:
    """[H, W] per-pixel start for the second search, made like the first round's depth map from the
    true (or matched) depth: smeared across depth edges (the propagation spreads depths), off by a
    smooth error of up to a few per cent and a jitter under one, wrong in a few patches (a wrong match
    that the propagation spread: a constant depth, or the right shape at a wrong depth) and missing in
    others, where the pipeline starts at the constant d0, as it does where the truth is 0 (sky)."""
    h, w = depth.shape
    known = depth > 0
    log_d0 = np.float32(np.log(d0))
    logd = np.where(known, np.log(np.where(known, depth, 1.0)), log_d0).astype(np.float32)
    lo, hi = (float(logd[known].min()), float(logd[known].max())) if known.any() else (log_d0, log_d0)
    sigma = rng.uniform(0.0, 3.0)
    if sigma > 0.3:
        logd = cv2.GaussianBlur(logd, (0, 0), sigma)
    coarse = rng.normal(size=(max(h // 32, 2), max(w // 32, 2))).astype(np.float32) * rng.uniform(0.0, 0.05)
    logd += cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    logd += rng.normal(size=(h, w)).astype(np.float32) * np.float32(rng.uniform(0.0, 0.005))
    logd[~known] = log_d0
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(rng.integers(0, 8))):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry, rx = rng.uniform(0.03, 0.25) * h, rng.uniform(0.03, 0.25) * w
        blob = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        kind = rng.uniform()
        if kind < 0.4:
            logd[blob] = log_d0
        elif kind < 0.7:
            logd[blob] = rng.uniform(lo - 0.3, hi + 0.3)
        else:
            logd[blob] += np.float32(rng.uniform(-0.3, 0.3))
    return np.exp(logd).astype(np.float64)


def make_batch(samples: list[dict], device) -> dict:
    """Stack pairs (dicts of numpy arrays) into tensors on device. A batch with per-pixel starts
    gives its constant ones as maps of their value (the same lines: level_lines)."""
    starts = [np.asarray(s["depth0"], np.float64) for s in samples]
    if any(d.ndim == 2 for d in starts):
        size = next(d.shape for d in starts if d.ndim == 2)
        samples = [dict(s, depth0=np.broadcast_to(d, size)) for s, d in zip(samples, starts)]

    def t(key, dtype=torch.float32, i=None):   # i: the i-th entry of a per-sample list (the other sources)
        return torch.as_tensor(np.stack([s[key] if i is None else s[key][i] for s in samples]), dtype=dtype,
                               device=device)
    out = dict(
        ref=t("ref_image").permute(0, 3, 1, 2) / 255.0,
        src=t("src_image").permute(0, 3, 1, 2) / 255.0,
        K_ref=t("K_ref", torch.float64), K_src=t("K_src", torch.float64),
        T_ref=t("T_ref", torch.float64), T_src=t("T_src", torch.float64),
        depth=t("depth"), visible=t("visible", torch.bool), depth0=t("depth0", torch.float64),
    )
    # the other sources (sample_pair's other_sources), as many as every pair of the batch has
    m = min((len(s.get("other_images", ())) for s in samples), default=0)
    if m:
        out["others"] = [dict(image=t("other_images", i=i).permute(0, 3, 1, 2) / 255.0,
                              K=t("K_others", torch.float64, i), T=t("T_others", torch.float64, i))
                         for i in range(m)]
    return out


def crop_reference(view_depth: np.ndarray, K: np.ndarray, size: tuple[int, int], rng: np.random.Generator,
                   tries: int = 8) -> tuple[int, int, np.ndarray]:
    """A random window of `size` (h, w) in a reference of larger size: (y0, x0, K of the window).
    Corners on multiples of 4 so the window's levels 1 and 2 are blocks of the full image's; of a few
    random windows the one with the most ground truth (so a window of sky is rarely chosen)."""
    H, W = view_depth.shape
    h, w = size
    best = None
    for _ in range(tries):
        y0 = 4 * int(rng.integers(0, (H - h) // 4 + 1))
        x0 = 4 * int(rng.integers(0, (W - w) // 4 + 1))
        share = float((view_depth[y0:y0 + h, x0:x0 + w] > 0).mean())
        if best is None or share > best[0]:
            best = (share, y0, x0)
        if share > 0.5:
            break
    _, y0, x0 = best
    Kc = K.copy()
    Kc[0, 2] -= x0  # exact under the pixel-centre convention: pixel (x0 + i) becomes pixel i
    Kc[1, 2] -= y0
    return y0, x0, Kc


def turn_camera(cam_from_world: np.ndarray, K: np.ndarray, axis: np.ndarray, px: float) -> np.ndarray:
    """cam_from_world turned about its own centre by the angle that moves the image by px pixels at
    the focal distance (axis in camera coordinates); the centre stays where it is."""
    from .synth import _rot_axis
    out = cam_from_world.copy()
    out[:3] = _rot_axis(np.asarray(axis, float), px / float(K[0, 0])) @ cam_from_world[:3]
    return out


def perturb_camera(cam_from_world: np.ndarray, K: np.ndarray, max_px: float, rng: np.random.Generator) -> np.ndarray:
    """`turn_camera` about a random axis by up to max_px pixels (uniform): the calibration error of
    real photographs (sun3d's poses leave about 6 px)."""
    return turn_camera(cam_from_world, K, rng.normal(size=3), rng.uniform(0.0, max_px))


def sample_pair(views, rng: np.random.Generator, ref_index: int | None = None,
                crop: tuple[int, int] | None = None, pose_noise_px: float = 0.0,
                per_pixel_start: bool = False, other_sources: int = 0) -> dict:
    """A random (reference, source) pair of one scene and a random constant initial depth (with
    per_pixel_start, a per-pixel one made from it and the labels by `pixel_start`).

    views: sequence with .image [H,W,3] uint8, .depth [H,W], .K, .cam_from_world.
    crop: (h, w) of a random window of the reference; the source stays whole, so the window is
    matched at the pixel scale of the full image (training at the evaluation resolution for the
    cost of the window).
    pose_noise_px: the source camera handed to the network is off by up to this many pixels
    (`perturb_camera`); the visibility stays the true geometry's and "depth" (the labels) becomes
    `match_depth`, where the true match lies along the given camera's line.
    other_sources: also up to this many of the scene's other views (images, K, pose-noised cameras), for
    the multi-view correlation; drawn last, so the pair is the same without them.
    """
    n = len(views)
    r = 0 if ref_index is None else ref_index
    s = int(rng.integers(1, n)) if r == 0 else int(rng.choice([i for i in range(n) if i != r]))
    vr, vs = views[r], views[s]
    image, depth, K = vr.image, vr.depth, vr.K
    if crop is not None and tuple(crop) != depth.shape:
        y0, x0, K = crop_reference(depth, K, crop, rng)
        image = image[y0:y0 + crop[0], x0:x0 + crop[1]]
        depth = depth[y0:y0 + crop[0], x0:x0 + crop[1]]
    vis = visibility(depth, K, vr.cam_from_world, vs.depth, vs.K, vs.cam_from_world)
    d = depth[depth > 0]
    lo, hi = (float(d.min()), float(d.max())) if d.size else (1.0, 2.0)
    # a random constant start inside a widened depth range, as the paper trains
    d0 = float(np.exp(rng.uniform(np.log(lo * 0.7), np.log(hi * 1.4))))
    T_src = vs.cam_from_world
    if pose_noise_px > 0:
        # the labels follow the match, not the true depth: where the true point appears, read
        # along the line the network is given (an along-line error cannot be seen, so labelling the
        # true depth would be noise of up to pose_noise_px pixels at every level)
        T_src = perturb_camera(vs.cam_from_world, vs.K, pose_noise_px, rng)
        depth = match_depth(depth, K, vr.cam_from_world, vs.K, vs.cam_from_world, T_src)
        vis = vis & (depth > 0)
    start = pixel_start(depth, d0, rng) if per_pixel_start else d0
    out = dict(ref_image=np.ascontiguousarray(image), src_image=vs.image, K_ref=K, K_src=vs.K,
               T_ref=vr.cam_from_world, T_src=T_src, depth=np.ascontiguousarray(depth, np.float32),
               visible=vis, depth0=start)
    if other_sources > 0:
        # drawn after everything else, so a pair is the same with or without its other sources
        rest = [i for i in range(n) if i not in (r, s)]
        pick = [rest[i] for i in sorted(rng.permutation(len(rest))[:other_sources])]
        out["other_images"] = [views[o].image for o in pick]
        out["K_others"] = [views[o].K for o in pick]
        out["T_others"] = [perturb_camera(views[o].cam_from_world, views[o].K, pose_noise_px, rng)
                           if pose_noise_px > 0 else views[o].cam_from_world for o in pick]
    return out
