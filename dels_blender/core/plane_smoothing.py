"""Local plane smoothing (our addition, session 28): each depth becomes the value at its pixel of the plane fitted
to the depths around it on the same surface.

A source's match is noisy by a fraction of a pixel, and where the baseline is short that fraction is several per cent
of the depth (MODEL.md, Session 28: on the validation split 9 % of the pixels end between 2 % and 5 % off, with no
bias). Neighbouring depths on one surface carry that noise more or less independently, so a fit over a window
averages it away while a plane keeps the surface's slope. The fit is in inverse depth, which is affine in the pixel
coordinates on any plane seen by a pinhole camera (as in plane_fill.py), and weighted like a bilateral filter: only
depths within `tol` of the pixel's own (then of its first fit, with half the tolerance) take part, so a depth edge
stays where it is and a lone wrong depth, with no neighbours near it, stays as it is; a further fit takes the depths
near the plane before it, so a slanted surface's window is not cut to a band. Torch, on the depth's device.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F


@dataclass
class PlaneSmoothingOptions:
    """Chosen on held-out training scenes' final depth maps (MODEL.md, Session 28), not on the validation split."""

    radius: int = 24             # px: the window is (2·radius+1)² ...
    step: int = 6                # ... sampled every `step` px (9 × 9 samples)
    at_size: int = 640           # longest image side the two above are for; smaller images scale both down with it (at
    #                              320 px a 24-px radius loses, 12 px holds), larger ones keep them (at 1280 px 24 and 48 px
    #                              gain alike)
    tol: float = 0.05            # |log D - log D_pixel| of the depths that share the pixel's surface, first fit
    shrink: float = 0.5          # each further fit takes the depths within tol · shrink of the previous fit's plane
    fits: int = 2
    min_support: int = 12        # samples on the surface needed for a fit (of 81)
    confidence_power: float = 2.0  # each depth weighs confidence ** power (+ 0.001), so doubted depths count less


def smooth_planes(depth: torch.Tensor, confidence: Optional[torch.Tensor] = None,
                  opts: PlaneSmoothingOptions = PlaneSmoothingOptions()) -> torch.Tensor:
    """depth [H, W] (0 = none) and its confidence [H, W] -> the smoothed depth [H, W]; pixels without a depth keep
    none, and a pixel whose surface has too few samples for a fit keeps its depth."""
    H, W = depth.shape
    scale = min(1.0, max(H, W) / opts.at_size)
    r, step, dev = max(1, round(opts.radius * scale)), max(1, round(opts.step * scale)), depth.device
    valid = depth > 0
    log_d = torch.where(valid, torch.log(depth.clamp_min(1e-30)).float(), torch.full((H, W), float("nan"), device=dev))
    padded = F.pad(log_d[None, None], (r, r, r, r), value=float("nan"))[0, 0]
    if confidence is None:
        weight = torch.ones((H, W), device=dev)
    else:
        weight = confidence.float().clamp(0, 1) ** opts.confidence_power + 1e-3
    padded_w = F.pad(weight[None, None], (r, r, r, r))[0, 0]
    offsets = [(dy, dx) for dy in range(-r, r + 1, step) for dx in range(-r, r + 1, step)]
    centre = log_d.clone()
    # the previous fit's plane relative to its centre value, 1 + sx·x + sy·y (the first fit: the pixel's own depth,
    # flat): samples are on the surface where they lie within tol of it, so a slanted window is not cut to a band
    sx = torch.zeros((H, W), device=dev)
    sy = torch.zeros((H, W), device=dev)
    tol = float(opts.tol)
    fitted = torch.zeros((H, W), dtype=torch.bool, device=dev)
    for fit in range(int(opts.fits)):
        # weighted least squares of w / w_centre = c + a·x + b·y, x and y the offsets / radius: inverse depth
        # relative to the centre's is near 1, so float32 is well conditioned at any depth scale
        S = torch.zeros((9, H, W), device=dev)
        count = torch.zeros((H, W), device=dev)
        for dy, dx in offsets:
            ln = padded[r + dy:r + dy + H, r + dx:r + dx + W]
            x, y = dx / r, dy / r
            # the first fit's plane is flat (log 1 = 0): no need to compute it
            plane = torch.log((1 + sx * x + sy * y).clamp_min(1e-3)) if fit else 0.0
            on = (centre - ln - plane).abs() < tol  # False where either is NaN
            m = on * padded_w[r + dy:r + dy + H, r + dx:r + dx + W]
            rel = torch.where(on, torch.exp(centre - ln), torch.zeros_like(ln)) * m
            count += on
            S[0] += m
            S[1] += m * x
            S[2] += m * y
            S[3] += m * (x * x)
            S[4] += m * (x * y)
            S[5] += m * (y * y)
            S[6] += rel
            S[7] += rel * x
            S[8] += rel * y
        A = torch.stack([S[0], S[1], S[2], S[1], S[3], S[4], S[2], S[4], S[5]], -1).view(H, W, 3, 3)
        # a small ridge on the slopes: samples along a line leave one slope free, and the value at the centre
        # must not follow it
        ridge = torch.tensor([0.0, 1e-3, 1e-3], device=dev)
        A = A + torch.diag_embed(S[0, ..., None] * ridge + 1e-6)
        sol = torch.linalg.solve(A, S[6:].permute(1, 2, 0)[..., None])[..., 0]
        c = sol[..., 0]
        fitted = valid & (count >= opts.min_support) & torch.isfinite(c) & (c > 0.5) & (c < 2.0)
        centre = torch.where(fitted, centre - torch.log(c.clamp_min(1e-6)), log_d)
        sx = torch.where(fitted, sol[..., 1] / c, torch.zeros_like(c))
        sy = torch.where(fitted, sol[..., 2] / c, torch.zeros_like(c))
        tol *= opts.shrink
    return torch.where(fitted, torch.exp(centre).to(depth.dtype), depth)
