"""Depth-edge selection (our addition, session 45; no weights): near a depth edge of a view's map, each pixel takes the
depth that its neighbours of the same colour agree on, among its own, its sources' candidates and its neighbours'.

A matcher that aggregates over a window puts the pixels next to a depth edge on the surface across it (the
foreground "fattens" into the background, and between a fence's bars the background takes the bars' depth). Often
the right depth is at hand: one of the pixel's candidates (a third of the wrong pixels near the split's true depth
edges), or the map a few pixels away (MODEL.md, Session 45), and the pixels of the pixel's own colour around it are
most often on its surface. So, where the map's log depth spans more than `edge_spread` inside the window, every
hypothesis (the pixel's depth, each candidate that is confident enough, and the map's depths `neighbour_step` px away
in the 8 directions) is scored by the window's depths within `agree` of it, each weighted by its confidence, its colour
likeness and its distance (a joint-bilateral vote), and the best one wins; the pixel's own depth has its score
multiplied by `own_bias`, so another must win clearly. A fattened band is peeled from the outside in, so `passes`
passes run, each after the first only near the pixels the one before changed. Away from edges nothing changes, and
the confidence stays the pixel's. Torch, on the map's device, over the edge pixels only.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class EdgeSelectionOptions:
    """Chosen on cached view-0 maps of 26 held-out training scenes and 6 split scenes (MODEL.md, Session 45)."""

    radius: int = 5              # px: the window is (2r+1)²
    window_step: int = 2         # px between the window's voters (6 × 6 of them: a fifth of the time of every pixel)
    colour_sigma: float = 20.0   # grey levels (RGB distance) of the colour likeness' Gaussian
    space_sigma: float = 3.0     # px
    agree: float = 0.02          # log depth within which a neighbour supports a hypothesis
    own_bias: float = 1.5        # the pixel's own depth's score is multiplied by this
    confident: float = 0.1       # confidence from which a depth votes and a candidate is a hypothesis (the default
    #                              β filter's, fixed, so that every β of a run scores the one selection)
    edge_spread: float = 0.05    # log depth range in the window from which a pixel is near an edge
    neighbour_step: int = 4      # px: the map's depths this far away in the 8 directions are hypotheses too (0: none)
    passes: int = 2              # a fattened band is peeled from its outside in, a layer or two per pass


def select_at_edges(image: torch.Tensor, depth: torch.Tensor, confidence: torch.Tensor, cand_depth: torch.Tensor,
                    cand_confidence: torch.Tensor, opts: EdgeSelectionOptions | None = None
                    ) -> tuple[torch.Tensor, int]:
    """image [H, W, 3] (uint8 or float grey levels), depth and confidence [H, W] (depth 0 = none), the candidates'
    depths (0 = none) and confidences [N, H, W] -> (depth [H, W], pixels changed). Pixels whose confidence is below
    `confident` are left as they are (they neither vote nor change)."""
    opts = opts or EdgeSelectionOptions()
    H, W = depth.shape
    r = opts.radius
    colour = torch.as_tensor(image, device=depth.device).float().reshape(H * W, -1)
    kept = (depth > 0) & (confidence >= opts.confident)
    cand_ok = ((cand_depth > 0) & (cand_confidence >= opts.confident)).reshape(len(cand_depth), -1)
    cand_log = torch.log(torch.where(cand_depth > 0, cand_depth, torch.ones_like(cand_depth))).float()
    cand_log = cand_log.reshape(len(cand_depth), -1)
    conf = torch.where(kept, confidence, torch.zeros_like(confidence)).float().reshape(-1)
    log_d = torch.log(torch.where(kept, depth, torch.ones_like(depth))).float()
    start = log_d
    active = torch.ones_like(kept)
    for _ in range(opts.passes):
        # near an edge: the kept depths in the window span more than edge_spread
        hi = F.max_pool2d(torch.where(kept, log_d, torch.full_like(log_d, -1e9))[None, None], 2 * r + 1, 1, r)[0, 0]
        lo = -F.max_pool2d(torch.where(kept, -log_d, torch.full_like(log_d, -1e9))[None, None], 2 * r + 1, 1, r)[0, 0]
        at = torch.nonzero((kept & active & (hi - lo > opts.edge_spread)).reshape(-1)).flatten()
        if not len(at):
            break
        new = _select(colour, log_d, kept, conf, cand_log, cand_ok, at, opts)
        moved = new != log_d.reshape(-1)[at]
        if not moved.any():
            break
        changed = torch.zeros(H * W, dtype=torch.bool, device=depth.device)
        changed[at[moved]] = True
        log_d = log_d.reshape(-1).clone()
        log_d[at] = new
        log_d = log_d.reshape(H, W)
        # the next pass looks again only where this one changed a vote
        active = F.max_pool2d(changed.reshape(1, 1, H, W).float(), 2 * r + 1, 1, r)[0, 0] > 0
    moved = kept & (log_d != start)
    return torch.where(moved, log_d.exp().to(depth.dtype), depth), int(moved.sum())


def _select(colour, log_d, kept, conf, cand_log, cand_ok, at, opts) -> torch.Tensor:
    """The winning log depth [P] of each pixel at flat indices `at` [P]."""
    H, W = log_d.shape
    r, n = opts.radius, opts.neighbour_step
    y, x = at // W, at % W
    flat_d, flat_k = log_d.reshape(-1), kept.reshape(-1)

    def at_offset(oy, ox):
        """The flat indices of the pixels (y + oy, x + ox), and whether they lie in the image."""
        yy, xx = y + oy, x + ox
        inside = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
        return (yy.clamp(0, H - 1) * W + xx.clamp(0, W - 1)), inside

    hyps, hyp_ok = [flat_d[at], *cand_log[:, at]], [torch.ones_like(at, dtype=torch.bool), *cand_ok[:, at]]
    if n:
        for oy, ox in ((0, n), (0, -n), (n, 0), (-n, 0), (n, n), (-n, -n), (n, -n), (-n, n)):
            i, inside = at_offset(oy, ox)
            hyps.append(flat_d[i])
            hyp_ok.append(inside & flat_k[i])
    hyps, hyp_ok = torch.stack(hyps), torch.stack(hyp_ok)
    ci = colour[at]
    score = torch.zeros_like(hyps)
    for dy in range(-r, r + 1, opts.window_step):
        for dx in range(-r, r + 1, opts.window_step):
            i, inside = at_offset(dy, dx)
            dc = ((colour[i] - ci) ** 2).sum(1)
            wgt = torch.where(inside, conf[i], torch.zeros_like(dc)) * torch.exp(
                -dc / (2 * opts.colour_sigma ** 2) - (dy * dy + dx * dx) / (2 * opts.space_sigma ** 2))
            score += wgt * ((flat_d[i][None] - hyps).abs() < opts.agree)
    score[0] *= opts.own_bias
    score = torch.where(hyp_ok, score, torch.full_like(score, -1.0))
    return torch.gather(hyps, 0, score.argmax(0)[None])[0]
