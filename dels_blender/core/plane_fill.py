"""Plane fill (our addition, session 24): textureless regions take the plane their confident surroundings agree on.

A region of the photo without texture gives the matcher nothing to find along the line, so no
source's estimate there is right (MODEL.md, Session 24: on the validation split the flat
backgrounds are where most pixels are lost) and the propagation net, whose steps reach 31 px, does
not cross them. Such regions are mostly planes (floors, walls, box faces). Here the photo is cut into
connected regions of low gradient; for each large one a plane is fitted by RANSAC to the confident
depths (the fused one and every source's) in and around it, in inverse depth, which is affine in the
pixel coordinates for any pinhole camera: 1/z = a·u + b·v + c. Where the plane explains enough of
them, the region's pixels that the default β filter would drop take the plane's depth (or keep theirs where
it is on the plane) and the share of the confident depths it explains as their confidence (what the
β filter then reads); the depths it keeps stay.
numpy and OpenCV only.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PlaneFillOptions:
    """Chosen on training fusions and sun3d_room's own (MODEL.md, Session 24), not on the validation split."""

    gradient: float = 6.0        # grey levels per pixel (after a σ = 1.5 px blur) below which a pixel is flat
    min_area: float = 0.005      # share of the image a flat region needs to be filled
    min_brightness: float = 24.0  # mean grey level below which a flat region is left alone: unlit, most often an
    #                               empty background (an object photographed against black cloth) or a dark shadow
    ring: int = 4                # px around the region whose depths count as its evidence too
    confident: float = 0.5       # confidence from which a depth is evidence
    # confidence below which a depth may be replaced: the default β filter's (FusionOptions.beta), fixed, so that a
    # run's figures at any β filter are those of the one fill (training.evaluate scores several βs from one run)
    replace_below: float = 0.1
    support: float = 0.15        # share of the evidence the plane must explain
    tol: float = 0.01            # relative depth: a depth the plane explains
    min_evidence: int = 200      # confident depths a region needs
    iterations: int = 256        # RANSAC hypotheses per region
    max_samples: int = 6000      # evidence used per region (a random subset beyond)
    min_spread: float = 10.0     # px: the explained depths' spread across their weaker axis (not on a line)


def flat_regions(image: np.ndarray, gradient: float, min_area_px: int) -> list[np.ndarray]:
    """image [H, W, 3] uint8 -> boolean masks of its connected low-gradient regions of at least min_area_px."""
    g = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.5)
    # Sobel's 3x3 kernel sums 8 differences: /8 gives grey levels per pixel
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
    flat = (np.sqrt((gx ** 2 + gy ** 2).sum(-1)) < gradient).astype(np.uint8)
    flat = cv2.erode(flat, np.ones((3, 3), np.uint8))  # so that a one-pixel bridge does not join two regions
    n, lab, stats, _ = cv2.connectedComponentsWithStats(flat, connectivity=4)
    return [lab == i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area_px]


def fit_plane(u: np.ndarray, v: np.ndarray, w: np.ndarray, opts: PlaneFillOptions, rng: np.random.Generator):
    """RANSAC plane w = a·u + b·v + c through the points (inverse depths w) -> (a, b, c) and the share
    of the points it explains, or (None, 0.0) where none explains them across two dimensions."""
    n = len(w)
    A = np.stack([u, v, np.ones_like(u)], 1)
    picks = np.stack([rng.choice(n, 3, replace=False) for _ in range(opts.iterations)])
    M, y = A[picks], w[picks]
    ok = np.abs(np.linalg.det(M)) > 1e-9
    if not ok.any():
        return None, 0.0
    planes = np.linalg.solve(M[ok], y[ok][..., None])[..., 0]              # [h, 3]
    inliers = np.abs(A @ planes.T - w[:, None]) < opts.tol * w[:, None]     # [n, h]
    best = inliers[:, inliers.sum(0).argmax()]
    p, *_ = np.linalg.lstsq(A[best], w[best], rcond=None)                  # refit on the consensus
    best = np.abs(A @ p - w) < opts.tol * w
    q = np.stack([u[best], v[best]], 1)
    if len(q) < 3 or np.linalg.svd(q - q.mean(0), compute_uv=False)[-1] / np.sqrt(len(q)) < opts.min_spread:
        return None, 0.0  # the points it explains lie on a line (an edge): any plane through it would do
    return p, float(best.mean())


def plane_in_region(u: np.ndarray, v: np.ndarray, w: np.ndarray, region_u: np.ndarray, region_v: np.ndarray,
                    opts: PlaneFillOptions, rng: np.random.Generator):
    """Evidence points (pixel u, v; inverse depth w) -> (plane (a, b, c), the share of the evidence it explains, its
    inverse depth at the region's pixels region_u, region_v), or None where the evidence is too little, no plane
    explains opts.support of it, or the plane passes behind the camera inside the region (not a surface seen there).
    Above opts.max_samples points, a random subset is fitted."""
    if len(w) < opts.min_evidence:
        return None
    if len(w) > opts.max_samples:
        i = rng.choice(len(w), opts.max_samples, replace=False)
        u, v, w = u[i], v[i], w[i]
    p, share = fit_plane(u, v, w, opts, rng)
    if p is None or share < opts.support:
        return None
    wp = p[0] * region_u + p[1] * region_v + p[2]
    if (wp <= 0).any():
        return None
    return p, share, wp


def fill_planes(image: np.ndarray, depth: np.ndarray, confidence: np.ndarray, cand_depth: np.ndarray,
                cand_confidence: np.ndarray, opts: PlaneFillOptions | None = None, seed: int = 0):
    """image [H, W, 3] uint8, depth and confidence [H, W] (depth 0 = none), the sources' candidate depths
    and confidences [N, H, W] -> (depth, confidence, pixels filled). Only the pixels that the default β
    filter would drop (confidence below opts.replace_below), or that have no depth, are filled; the
    kept ones stay as they are: letting the plane overrule kept but doubtful matches gains on renders
    and loses on the real room, where the C-Net ranks errors poorly (MODEL.md, Session 24).
    Deterministic for a given seed."""
    opts = opts or PlaneFillOptions()
    H, W = depth.shape
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    out, out_conf = depth.copy(), confidence.copy()
    evidence = [(depth, confidence)] + list(zip(cand_depth, cand_confidence))
    kernel = np.ones((2 * opts.ring + 1,) * 2, np.uint8)
    filled = 0
    grey = image.mean(-1)
    for m in flat_regions(image, opts.gradient, int(opts.min_area * H * W)):
        if grey[m].mean() < opts.min_brightness:
            continue
        around = cv2.dilate(m.astype(np.uint8), kernel) > 0
        pts = [(uu[k], vv[k], 1.0 / d[k]) for d, c in evidence for k in [around & (d > 0) & (c >= opts.confident)]]
        u, v, w = (np.concatenate(x) for x in zip(*pts))
        found = plane_in_region(u, v, w, uu[m], vv[m], opts, rng)
        if found is None:
            continue
        _, share, wp = found
        dp = (1.0 / wp).astype(depth.dtype)
        cur, cc = depth[m], confidence[m]
        kept = (cur > 0) & (cc >= opts.replace_below)
        on_plane = (cur > 0) & (np.abs(cur - dp) < opts.tol * dp)
        # a kept depth stays as it is; the others end on the plane, with the plane's evidence as their confidence
        out[m] = np.where(kept | on_plane, cur, dp)
        out_conf[m] = np.where(kept, cc, np.maximum(cc, share).astype(confidence.dtype))
        filled += int((~kept & ~on_plane).sum())
    return out, out_conf, filled
