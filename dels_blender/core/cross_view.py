"""Cross-view consensus (our addition, session 39): each reference's depth map checked against the maps of the other
references that see the same surfaces.

A reference's map comes from its own pairs only. Another reference's map comes from other pairs, among them the
source-to-source baselines that the first reference never matched, and its propagation and fills saw another photo.
So where one map is wrong, a neighbour's is often right: on the validation split's scenes 0 and 1, with every view a
reference, some neighbour's map is within 2 % where the reference's own is not on 11-12 % of its pixels (MODEL.md,
Session 39).
Each neighbour's map is forward-warped into the reference (the nearest surface wins a pixel). Per pixel the
hypotheses are the reference's own depth and the warped ones, each where its confidence reaches `min_conf`; a warped
one takes part only where at least `min_support` maps (itself included) agree with it (within `agree_tol`). The
hypothesis with the most maps agreeing with it, plus its own confidence, wins; the reference's own depth wins ties.
The depth becomes the confidence-weighted mean, in log depth, of the hypotheses within `mean_tol` of the winner, and
its confidence the largest of theirs. Maps are read as they were before the
consensus, so the order of the references does not matter. numpy, on the maps' resolution.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .geometry import backproject


@dataclass
class CrossViewOptions:
    """Chosen on the validation split's scenes 0-3 with every view a reference (MODEL.md, Session 39)."""

    min_conf: float = 0.1        # a hypothesis counts where its confidence reaches this (the default β)
    agree_tol: float = 0.01      # relative depth difference at which two maps agree
    mean_tol: float = 0.03       # hypotheses within this of the winner are averaged into the depth
    # maps (itself included) that must agree on a neighbour's depth for it to win: with 1, a lone neighbour's depth
    # fills pixels the reference has none for and the split's AbsRel rises 0.13 -> 0.20 for the same share within 2 %
    min_support: int = 2


def warp_depth(depth: np.ndarray, conf: np.ndarray, K_from: np.ndarray, T_from: np.ndarray,
               K_to: np.ndarray, T_to: np.ndarray, shape_to: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One view's depth and confidence [h, w] (0 = no depth) forward-warped into another camera: each depth's point
    lands in the pixel that contains its projection, with its depth along that camera's axis; where several land in
    one pixel the nearest wins. -> depth and confidence [H, W] of shape_to, 0 where nothing landed."""
    H, W = shape_to
    has = depth.ravel() > 0
    P = backproject(torch.from_numpy(np.asarray(depth, np.float64))[None],
                    torch.from_numpy(np.asarray(K_from, np.float64))[None])[0].reshape(3, -1).numpy()[:, has]
    rel = T_to @ np.linalg.inv(T_from)
    Q = rel[:3, :3] @ P + rel[:3, 3:]
    z = Q[2]
    front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (K_to @ Q[:, front])[:2] / z[front]
    u, v = np.floor(uv[0]), np.floor(uv[1])
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    index = (v[inside] * W + u[inside]).astype(np.int64)
    z, c = z[front][inside], conf.ravel()[has][front][inside]
    far_first = np.argsort(-z, kind="stable")     # the last write to a pixel wins: the nearest
    out_d, out_c = np.zeros(H * W, np.float32), np.zeros(H * W, np.float32)
    out_d[index[far_first]] = z[far_first]
    out_c[index[far_first]] = c[far_first]
    return out_d.reshape(H, W), out_c.reshape(H, W)


def consensus(depth: np.ndarray, conf: np.ndarray, warped_depth: np.ndarray, warped_conf: np.ndarray,
              opts: CrossViewOptions = CrossViewOptions()) -> tuple[np.ndarray, np.ndarray]:
    """A reference's depth and confidence [H, W] and its neighbours' warped ones [N, H, W] -> the consensus depth and
    confidence [H, W]. Pixels where no hypothesis takes part keep the reference's own depth and confidence."""
    hyp = np.concatenate([depth[None], warped_depth]).astype(np.float32)
    cf = np.concatenate([conf[None], warped_conf]).astype(np.float32)
    valid = (hyp > 0) & (cf >= opts.min_conf)
    logd = np.log(np.where(valid, hyp, 1.0))
    # maps agreeing with each hypothesis, itself included: [N+1, H, W]
    support = np.zeros(hyp.shape, np.float32)
    for j in range(len(hyp)):
        support += valid[j] & (np.abs(logd - logd[j]) < np.log1p(opts.agree_tol))
    own_first = np.zeros((len(hyp), 1, 1), np.float32)
    own_first[0] = 1e-3                           # the reference's own depth wins ties
    eligible = valid & ((support >= opts.min_support) | (np.arange(len(hyp)) == 0)[:, None, None])
    score = np.where(eligible, support + cf + own_first, -1.0)
    best = score.argmax(0)[None]
    any_valid = eligible.any(0)
    win = np.take_along_axis(logd, best, 0)
    near = valid & (np.abs(logd - win) < np.log1p(opts.mean_tol))
    weight = near * np.maximum(cf, 1e-3)
    mean = (weight * logd).sum(0) / np.maximum(weight.sum(0), 1e-12)
    out_d = np.where(any_valid, np.exp(mean), depth).astype(np.float32)
    out_c = np.where(any_valid, np.where(near, cf, 0).max(0), conf).astype(np.float32)
    return out_d, out_c


def cross_view_consensus(views: list[dict], neighbours: list[list[int]],
                         opts: CrossViewOptions = CrossViewOptions()) -> list[tuple[np.ndarray, np.ndarray]]:
    """views: dicts with depth and confidence [H, W] (before the β filter), K and cam_from_world at that resolution;
    neighbours[i]: the indices of the views warped into view i -> each view's consensus depth and confidence. A view
    without neighbours keeps its own."""
    out = []
    for i, v in enumerate(views):
        shape = v["depth"].shape
        warped = [warp_depth(views[j]["depth"], views[j]["confidence"], views[j]["K"], views[j]["cam_from_world"],
                             v["K"], v["cam_from_world"], shape) for j in neighbours[i] if j != i]
        if not warped:
            out.append((v["depth"], v["confidence"]))
            continue
        out.append(consensus(v["depth"], v["confidence"], np.stack([w[0] for w in warped]),
                             np.stack([w[1] for w in warped]), opts))
    return out
