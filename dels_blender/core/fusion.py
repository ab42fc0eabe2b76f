"""Fusion: per reference the geometry-aware fusion of the N per-source depth maps (paper Sec. 3.5),
then across references a multi-view geometric consistency check and point fusion.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .config import FusionOptions
from .geometry import backproject
from .results import PointCloud


def local_agreement(depth: torch.Tensor, valid: torch.Tensor, radius: int = FusionOptions.coherence_radius,
                    tol: float = FusionOptions.coherence_tol, step: int = FusionOptions.coherence_step) -> torch.Tensor:
    """Per candidate map, the share of the pixels sampled every `step` px in a (2·radius+1)² window
    whose depth in the same map lies within `tol` (difference of log depths) of the window centre's.

    A wrong match of the ER-Net is mostly a lone jump, a right one agrees with its neighbours on the
    same surface. depth, valid: [N, H, W] -> [N, H, W] in 0..1 (0 where not valid).
    """
    H, W = depth.shape[-2:]
    r = int(radius)
    # NaN where not valid (and outside the image): every comparison with it is False, so an
    # invalid centre counts 0
    ld = torch.log(depth.clamp_min(1e-12)).float()
    ld = torch.where(valid, ld, torch.full_like(ld, float("nan")))
    P = F.pad(ld, (r, r, r, r), value=float("nan"))
    count = torch.zeros_like(ld)
    offsets = range(0, 2 * r + 1, max(int(step), 1))
    for dy in offsets:
        for dx in offsets:
            count += (P[:, dy:dy + H, dx:dx + W] - ld).abs_() < tol
    return (count / len(offsets) ** 2).to(depth.dtype)


def fuse_candidates(depth: torch.Tensor, conf: torch.Tensor, delta_depth: torch.Tensor,
                    valid: torch.Tensor, omega: float = 0.2, eta: float = 0.01,
                    coherence: float = 0.0, radius: int = FusionOptions.coherence_radius,
                    tol: float = FusionOptions.coherence_tol, step: int = FusionOptions.coherence_step):
    """Geometry-aware fusion of N candidates per pixel.

    depth, conf, delta_depth: [N, H, W]; valid: [N, H, W] bool.
    1. N_ω = candidates with confidence > ω; n* = argmin ΔD over N_ω (highest confidence if empty);
    2. average all candidates within relative distance η of D^{n*} (mask M^n, Eq. 7-8);
    the confidence is fused with the same mask. Returns depth [H, W], confidence [H, W] (0 = none).
    coherence > 0 (our addition, FusionOptions.coherent) picks n* in N_ω by the largest
    local_agreement - coherence · log(ΔD / D) instead: the finest partition still wins among
    candidates that are equally coherent, a lone outlier no longer wins by a finer ΔD.
    """
    inf = torch.tensor(float("inf"), device=depth.device)
    cand = valid & (conf > omega)
    if coherence > 0:
        rel_dd = (delta_depth / depth.clamp_min(1e-12)).clamp_min(1e-12)
        score = coherence * torch.log(rel_dd) - local_agreement(depth, valid, radius, tol, step)
        score = torch.where(cand, score, inf)
    else:
        score = torch.where(cand, delta_depth, inf)
    n_fine = score.argmin(0)
    n_conf = torch.where(valid, conf, torch.full_like(conf, -1.0)).argmax(0)
    n_star = torch.where(cand.any(0), n_fine, n_conf)  # [H, W]
    d_star = depth.gather(0, n_star.unsqueeze(0))[0]
    M = valid & ((depth - d_star).abs() < eta * d_star.clamp_min(1e-12))
    cnt = M.sum(0)
    Mf = M.to(depth.dtype)
    fused_d = (Mf * depth).sum(0) / cnt.clamp_min(1)
    fused_c = (Mf * conf).sum(0) / cnt.clamp_min(1)
    has = valid.any(0) & (cnt > 0)
    return torch.where(has, fused_d, torch.zeros_like(fused_d)), torch.where(has, fused_c, torch.zeros_like(fused_c))


def fuse_with_options(depth: torch.Tensor, conf: torch.Tensor, delta_depth: torch.Tensor, valid: torch.Tensor,
                      fo: FusionOptions):
    """fuse_candidates under a job's FusionOptions (the coherent rule or the paper's) -> depth, confidence [H, W]."""
    return fuse_candidates(depth, conf, delta_depth, valid, fo.omega, fo.eta,
                           coherence=fo.coherence_weight if fo.coherent else 0.0,
                           radius=fo.coherence_radius, tol=fo.coherence_tol, step=fo.coherence_step)


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame unit normals [3, H, W] from a depth map [H, W], facing the camera."""
    P = backproject(depth[None], K[None])[0]  # [3, H, W]
    Pp = F.pad(P[None], (1, 1, 1, 1), mode="replicate")[0]
    dx = Pp[:, 1:-1, 2:] - Pp[:, 1:-1, :-2]
    dy = Pp[:, 2:, 1:-1] - Pp[:, :-2, 1:-1]
    n = torch.cross(dx, dy, dim=0)
    n = n / n.norm(dim=0, keepdim=True).clamp_min(1e-12)
    facing = (n * P).sum(0) > 0
    return torch.where(facing.unsqueeze(0), -n, n)


def view_points(depth: np.ndarray, conf: np.ndarray, image: np.ndarray, K: np.ndarray,
                cam_from_world: np.ndarray, mask: np.ndarray | None = None) -> PointCloud:
    """World points of the pixels with depth > 0 (and mask), with colour, confidence and normals."""
    d = torch.as_tensor(depth, dtype=torch.float64)
    Kt = torch.as_tensor(K, dtype=torch.float64)
    keep = depth > 0 if mask is None else (depth > 0) & mask
    P = backproject(d[None], Kt[None])[0].numpy()  # [3, H, W]
    N = normals_from_depth(d, Kt).numpy()
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    pc = P[:, keep].T
    xyz = (pc - t) @ R  # R^T (p - t)
    nrm = N[:, keep].T @ R
    return PointCloud(xyz.astype(np.float32), image[keep].astype(np.uint8),
                      conf[keep].astype(np.float32), nrm.astype(np.float32))


def _consistency(ref: dict, other: dict, opts: FusionOptions):
    """For every ref pixel: is it consistent with `other`'s depth map, and the matched world point."""
    Dr = ref["depth"]
    H, W = Dr.shape
    Kr, Tr = ref["K"], ref["T"]
    Ko, To = other["K"], other["T"]
    Do = other["depth"]
    Ho, Wo = Do.shape
    Pr = backproject(Dr[None], Kr[None])[0].reshape(3, -1)  # ref camera
    o_from_r = To @ torch.linalg.inv(Tr)
    Po = o_from_r[:3, :3] @ Pr + o_from_r[:3, 3:]
    z = Po[2]
    uv = (Ko @ Po)[:2] / z.clamp_min(1e-12)
    ui = torch.floor(uv[0]).long()
    vi = torch.floor(uv[1]).long()
    inside = (z > 0) & (ui >= 0) & (ui < Wo) & (vi >= 0) & (vi < Ho)
    uic, vic = ui.clamp(0, Wo - 1), vi.clamp(0, Ho - 1)
    do = Do[vic, uic]
    inside &= do > 0
    # back-project the other view's depth at that pixel and bring it back to the reference
    pix = torch.stack([uic.to(Dr.dtype) + 0.5, vic.to(Dr.dtype) + 0.5, torch.ones_like(do)])
    Qo = torch.linalg.inv(Ko) @ pix * do
    r_from_o = torch.linalg.inv(o_from_r)
    Qr = r_from_o[:3, :3] @ Qo + r_from_o[:3, 3:]
    uv_back = (Kr @ Qr)[:2] / Qr[2].clamp_min(1e-12)
    v, u = torch.meshgrid(torch.arange(H, dtype=Dr.dtype) + 0.5, torch.arange(W, dtype=Dr.dtype) + 0.5, indexing="ij")
    reproj = torch.sqrt((uv_back[0] - u.reshape(-1)) ** 2 + (uv_back[1] - v.reshape(-1)) ** 2)
    dr = Dr.reshape(-1)
    rel = (Qr[2] - dr).abs() / dr.clamp_min(1e-12)
    ok = inside & (dr > 0) & (reproj < opts.max_reproj_error) & (rel < opts.max_depth_error)
    Qw = torch.linalg.inv(Tr)[:3, :3] @ Qr + torch.linalg.inv(Tr)[:3, 3:]
    return ok.reshape(H, W), Qw.reshape(3, H, W)


def fuse_views(views: list[dict], opts: FusionOptions) -> tuple[PointCloud, list[np.ndarray]]:
    """Multi-view geometric consistency and point fusion.

    views: dicts with depth [H, W], confidence [H, W], image [H, W, 3] uint8, K [3, 3],
    cam_from_world [4, 4] (numpy). A pixel is kept when at least opts.min_num_views views
    (itself included) agree within max_reproj_error px and max_depth_error relative depth; its
    point is the average of the agreeing views' points. Returns the cloud and per-view keep masks.
    """
    tv = [dict(depth=torch.as_tensor(v["depth"], dtype=torch.float64),
               K=torch.as_tensor(v["K"], dtype=torch.float64),
               T=torch.as_tensor(v["cam_from_world"], dtype=torch.float64)) for v in views]
    clouds, masks = [], []
    for i, v in enumerate(views):
        ref = tv[i]
        H, W = ref["depth"].shape
        count = torch.ones(H, W, dtype=torch.int64)
        T_inv = torch.linalg.inv(ref["T"])
        Pr = backproject(ref["depth"][None], ref["K"][None])[0]
        acc = T_inv[:3, :3] @ Pr.reshape(3, -1) + T_inv[:3, 3:]
        acc = acc.reshape(3, H, W).clone()
        for j in range(len(views)):
            if j == i:
                continue
            ok, Qw = _consistency(ref, tv[j], opts)
            count += ok.long()
            acc += torch.where(ok.unsqueeze(0), Qw, torch.zeros_like(Qw))
        keep = (ref["depth"] > 0) & (count >= opts.min_num_views)
        if len(views) == 1:
            keep = ref["depth"] > 0
        mean = acc / count.unsqueeze(0)
        N = normals_from_depth(ref["depth"], ref["K"])
        Nw = (T_inv[:3, :3] @ N.reshape(3, -1)).reshape(3, H, W)
        km = keep.numpy()
        clouds.append(PointCloud(mean[:, keep].T.numpy().astype(np.float32),
                                 np.asarray(v["image"])[km].astype(np.uint8),
                                 np.asarray(v["confidence"])[km].astype(np.float32),
                                 Nw[:, keep].T.numpy().astype(np.float32)))
        masks.append(km)
    if not clouds:
        return PointCloud.empty(), masks
    return PointCloud(np.concatenate([c.xyz for c in clouds]), np.concatenate([c.rgb for c in clouds]),
                      np.concatenate([c.confidence for c in clouds]),
                      np.concatenate([c.normal for c in clouds])), masks
