"""A plane for each one-colour surface the photos give little signal for (a weak texture: a plain floor or wall).

Such a surface keeps one chromaticity across its shadows (a shadow scales the colour), so it is one region of
constant normalised r, g even where its brightness steps; a region with texture beyond the sensor noise is left to
the matcher, which can place it. A weak region's only matchable pixels are its brightness steps (the shadow edges and
the shading), so the plane is fitted by RANSAC to the sources' confident candidates there. A plane
that explains them is still taken only where it would hide none of the confident depths just around the region: such
a surface is most often the background, which the objects on it stand in front of (MODEL.md, Session 44). Then the
region's depths more than 5 % off the plane take the plane's. Unlike the plane fill (`plane_fill.py`, low-gradient
regions cut at every brightness step, which fills only the depths the β filter drops) this overrules kept depths: on
a weak surface the pipeline's depths form one coherent, confident enough, wrong surface (Session 43).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .plane_fill import PlaneFillOptions, plane_in_region


@dataclass(frozen=True)
class WeakSurfaceOptions:
    chroma_gradient: float = 0.004  # per px, of r / (r+g+b) and g / (r+g+b) after the blurs: below it, one colour
    min_brightness: float = 24.0    # grey level a pixel needs (the chromaticity of dark pixels is noise)
    min_area: float = 0.005         # share of the image a region needs
    edge: float = 3.0               # grey levels per px (σ = 1.5 px blur) from which a pixel is a brightness edge
    texture: float = 2.0            # grey levels per px above the sensor noise's (about 1 after the blur) ...
    max_texture_share: float = 0.10  # ... on more of a region than this: a texture the matcher can use, not weak
    confident: float = 0.5          # a candidate's confidence from which it is evidence
    support: float = 0.15           # share of the evidence the plane must explain
    ring: int = 6                   # px around the region whose confident depths the plane must not hide
    min_ring: int = 50              # confident depths the ring needs (fewer: the region is left alone)
    max_hidden: float = 0.02        # share of the ring's depths the plane may lie in front of ...
    hidden_tol: float = 0.03        # ... by more than this (relative depth)
    replace_off: float = 0.05       # a depth this far off the plane (relative) takes the plane's


def weak_regions(image: np.ndarray, opts: WeakSurfaceOptions) -> tuple[list[np.ndarray], np.ndarray]:
    """image [H, W, 3] uint8 -> (regions of one chromaticity without texture, as [H, W] bool masks; the brightness
    gradient [H, W] in grey levels per px)."""
    H, W = image.shape[:2]
    blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.5)

    def gradient(x):
        return np.sqrt(((cv2.Sobel(x, cv2.CV_32F, 1, 0) / 8) ** 2 + (cv2.Sobel(x, cv2.CV_32F, 0, 1) / 8) ** 2).sum(-1))

    magnitude = gradient(blurred)
    chroma = cv2.GaussianBlur(blurred / (blurred.sum(-1, keepdims=True) + 1e-3), (0, 0), 2.0)[..., :2]
    one_colour = (gradient(np.ascontiguousarray(chroma)) < opts.chroma_gradient) & (blurred.mean(-1) > opts.min_brightness)
    one_colour = cv2.erode(one_colour.astype(np.uint8), np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(one_colour, connectivity=4)
    regions = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < opts.min_area * H * W:
            continue
        m = labels == k
        if (magnitude[m] > opts.texture).mean() <= opts.max_texture_share:
            regions.append(m)
    return regions, magnitude


def fill_weak_surfaces(image: np.ndarray, depth: np.ndarray, confidence: np.ndarray, cand_depth: np.ndarray,
                       cand_confidence: np.ndarray, opts: WeakSurfaceOptions | None = None, seed: int = 0):
    """image [H, W, 3] uint8, depth and confidence [H, W] (depth 0 = none), the sources' candidate depths (0 = none)
    and confidences [N, H, W] -> (depth, confidence, pixels changed). Deterministic for a given seed."""
    opts = opts or WeakSurfaceOptions()
    ransac = PlaneFillOptions(confident=opts.confident, support=opts.support)
    H, W = depth.shape
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    out, out_conf = depth.copy(), confidence.copy()
    changed = 0
    regions, magnitude = weak_regions(image, opts)
    ring_kernel = np.ones((2 * opts.ring + 1,) * 2, np.uint8)
    for m in regions:
        ring = (cv2.dilate(m.astype(np.uint8), ring_kernel) > 0) & ~m & (depth > 0) & (confidence >= opts.confident)
        if ring.sum() < opts.min_ring:
            continue
        k, v, u = np.nonzero((cand_depth > 0) & (cand_confidence >= opts.confident) & (m & (magnitude > opts.edge))[None])
        found = plane_in_region(u.astype(np.float64), v.astype(np.float64), 1.0 / cand_depth[k, v, u].astype(np.float64),
                                uu[m], vv[m], ransac, rng)
        if found is None:
            continue
        p, share, wp = found
        ring_w = p[0] * uu[ring] + p[1] * vv[ring] + p[2]
        if (depth[ring] * ring_w > 1 + opts.hidden_tol).mean() > opts.max_hidden:
            continue  # the plane would hide depths around the region that the photos place well
        dp = (1.0 / wp).astype(depth.dtype)
        cur, cc = depth[m], confidence[m]
        replace = (cur <= 0) | (np.abs(cur - dp) >= opts.replace_off * dp)
        out[m] = np.where(replace, dp, cur)
        # the region is on the plane now: its depths are as sure as the plane's evidence, at least
        out_conf[m] = np.maximum(cc, share).astype(confidence.dtype)
        changed += int(replace.sum())
    return out, out_conf, changed
