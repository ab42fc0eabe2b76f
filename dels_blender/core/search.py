"""The DELS iterative, coarse-to-fine epipolar line search (paper Sec. 3.2). No learning inside.

The classifier is an argument: ER-Net at inference and in training, an oracle in tests.
    classify(level, lines, E, delta) -> logits [B, K, H, W]
The search runs levels 2 -> 1 -> 0 (quarter, half, full resolution) with I_j iterations. Per pixel:
    inner set 1..k-2 centred on the current estimate, outer 0 and k-1 beyond the borders
    O_L = -(k-2)/2 δ, O_R = (k-2)/2 δ;  e = O_L + (l - 1) δ + δ/2   (Eq. 5)
    δ <- max(δ/2, ε_j) after an inner partition, unchanged after an outer one   (Eq. 6)
    a pixel stops at this level when it chose an inner partition with δ already at ε_j.
Between levels E and δ are upsampled (nearest) and doubled, since pixel units double.
Choice where the paper is open: δ carries over between levels (doubled) instead of being reset,
so the paper's δ = 4 px at level 2 with ε = 2, 1, 0.5 px gives 4 -> 2 | 4 -> 2 -> 1 | 2 -> 1 -> 0.5.
Addition (SearchOptions.subpartition, on by default): the final estimate is not the centre of each
pixel's last chosen partition but the probability-weighted mean of it and its two neighbours; it
changes only the reported E, never the search, so training is unaffected.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import torch
import torch.nn.functional as F

from .config import SearchOptions
from .errors import Cancelled
from .geometry import EpipolarLines

Classifier = Callable[[int, EpipolarLines, torch.Tensor, torch.Tensor], torch.Tensor]


def partition_labels(e_rel: torch.Tensor, delta: torch.Tensor, k: int) -> torch.Tensor:
    """Ground-truth partition of a relative residual (paper's Iverson-bracket sum), int64 [B, H, W]."""
    o_left = -(k - 2) / 2 * delta
    l = torch.floor((e_rel - o_left) / delta) + 1
    return l.clamp(0, k - 1).long()


def partition_shift(label: torch.Tensor, delta: torch.Tensor, k: int) -> torch.Tensor:
    """Relative residual e of Eq. 5 for a chosen partition."""
    o_left = -(k - 2) / 2 * delta
    return o_left + (label.to(delta.dtype) - 1) * delta + 0.5 * delta


def entropy_from_logits(logits: torch.Tensor) -> torch.Tensor:
    """Pixel-wise entropy of the partition probabilities softmax(logits [B, K, H, W]) -> [B, H, W]."""
    logp = torch.log_softmax(logits, 1)
    return -(logp.exp() * logp).sum(1)


def subpartition_offset(logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Where inside the chosen partition the match lies, in partition widths (-0.5..0.5): the
    probability-weighted mean of the chosen partition and its two neighbours (a local soft-argmax).
    The network splits its probability between two partitions when the match is near their border."""
    p = torch.softmax(logits, 1)
    k = p.shape[1]
    left = torch.gather(p, 1, (label - 1).clamp(0, k - 1)[:, None])[:, 0]
    mid = torch.gather(p, 1, label[:, None])[:, 0]
    right = torch.gather(p, 1, (label + 1).clamp(0, k - 1)[:, None])[:, 0]
    return ((right - left) / (left + mid + right)).clamp(-0.5, 0.5)


@dataclass
class IterationRecord:
    """What training needs of one iteration: the logits and the state they were computed from."""

    level: int
    logits: torch.Tensor      # [B, K, H, W]
    E_prev: torch.Tensor      # [B, H, W] residual before this iteration (detached)
    delta: torch.Tensor       # [B, H, W] partition width used
    active: torch.Tensor      # [B, H, W] bool, pixels still searching


@dataclass
class SearchResult:
    """Final state at the last level searched.

    E, delta (width of the final partition), depth, delta_depth (ΔD), entropy (C̃, summed over
    levels), last_outer: [B, H, W].
    """

    level: int
    E: torch.Tensor
    delta: torch.Tensor
    depth: torch.Tensor
    delta_depth: torch.Tensor
    entropy: torch.Tensor
    last_outer: torch.Tensor
    valid: torch.Tensor
    records: list[IterationRecord] = field(default_factory=list)


def _up(x: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(x.unsqueeze(1).float(), size=size, mode="nearest")[:, 0]


def dels_search(classify: Classifier, lines: Sequence[EpipolarLines], opts: SearchOptions,
                levels: Sequence[int] = (2, 1, 0), record: bool = False,
                cancel: Optional[Callable[[], bool]] = None,
                on_iteration: Optional[Callable[[int, int], None]] = None, centred: bool = False) -> SearchResult:
    """Run DELS. lines[j] are the epipolar lines at level j (index 0 = full resolution).

    centred=True: each iteration partitions the line around the estimate moved by half a partition,
    so the estimate is the centre of an inner partition rather than a border between two: choosing
    that partition keeps it where it is. For a search that starts at a good per-pixel estimate (the
    second search): on the paper's partitions a right start lies on the border of the two middle ones,
    and so does the truth after every following choice, the classifier's hardest case (from the truth
    itself the shipped nets end within 2 % at 32 % of the pixels, centred at 44 %: MODEL.md, Session 26)."""
    k = opts.k
    max_entropy = math.log(k)
    E = delta = None
    ent_sum = None
    last_outer = None
    records: list[IterationRecord] = []
    for n_level, j in enumerate(levels):
        L = lines[j]
        size = L.shape[-2:]
        if E is None:
            E = torch.zeros_like(L.d0)
            delta = torch.full_like(L.d0, opts.delta_init * 2.0 ** (j - 2))
        else:
            E = _up(E, size) * 2.0
            delta = _up(delta, size) * 2.0
            ent_sum = _up(ent_sum, size)
            last_outer = _up(last_outer, size) > 0.5
        E = L.clamp_residual(E)
        eps = opts.eps[j]
        delta = delta.clamp_min(eps)
        active = L.valid.clone()
        delta_last = delta.clone()
        ent_level = torch.zeros_like(L.d0)
        n_it = opts.iterations[j]
        level_outer = torch.zeros_like(L.valid)
        # sub-partition offset of each pixel's last decision, needed at the last level only
        refine = opts.subpartition and n_level == len(levels) - 1
        sub = torch.zeros_like(L.d0)
        for i in range(n_it):
            if cancel is not None and cancel():
                raise Cancelled()
            if centred:
                E = torch.where(active, L.clamp_residual(E + 0.5 * delta), E)
            logits = classify(j, L, E, delta)
            with torch.no_grad():
                lg = logits.detach().float()
                label = lg.argmax(1)
                ent_level += entropy_from_logits(lg) / n_it
                if record:
                    records.append(IterationRecord(j, logits, E.detach().clone(), delta.clone(), active.clone()))
                inner = (label >= 1) & (label <= k - 2)
                e = partition_shift(label, delta, k)
                E = torch.where(active, L.clamp_residual(E + e), E)
                stop = active & inner & (delta <= eps * (1 + 1e-6))
                level_outer = torch.where(active, ~inner, level_outer)
                delta_last = torch.where(active, delta, delta_last)
                if refine:
                    sub = torch.where(active & inner, subpartition_offset(lg, label) * delta, sub)
                delta = torch.where(active & inner, (delta * 0.5).clamp_min(eps), delta)
                active = active & ~stop
            if on_iteration is not None:
                on_iteration(j, i)
        ent_sum = ent_level if ent_sum is None else ent_sum + ent_level
        last_outer = level_outer
    L = lines[levels[-1]]
    with torch.no_grad():
        if opts.subpartition:
            E = torch.where(last_outer, E, L.clamp_residual(E + sub))
        ent = torch.where(last_outer, torch.full_like(ent_sum, max_entropy * len(levels)), ent_sum)
    return finish(L, levels[-1], E, delta_last, ent, last_outer, records)


@torch.no_grad()
def finish(L: EpipolarLines, level: int, E: torch.Tensor, delta_last: torch.Tensor, entropy: torch.Tensor,
           last_outer: torch.Tensor, records: Optional[list] = None) -> SearchResult:
    """The result for final residuals E on lines L: depth, ΔD and validity follow from E."""
    depth = L.residual_to_depth(E)
    # ΔD of the final partition: the width it was chosen at, not the halved next one
    ddepth = L.depth_interval(E, delta_last)
    # an estimate pinned at an end of the line (depth 0 or infinity) walked off it: no match
    inside = (E - L.E_lo > 0.5 * delta_last) & (L.E_hi - E > 0.5 * delta_last)
    valid = L.valid & torch.isfinite(depth) & (depth > 0) & inside
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    return SearchResult(level, E, delta_last, depth, ddepth, entropy, last_outer, valid, records or [])


def oracle_classifier(gt_depth: Sequence[Optional[torch.Tensor]], k: int) -> Classifier:
    """A classifier that answers the true partition (tests, upper bounds).

    gt_depth[j]: [B, H, W] true depth at level j (0 = unknown: answers the middle partition).
    """

    def classify(level: int, L: EpipolarLines, E: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        d = gt_depth[level]
        E_gt = L.depth_to_residual(d.clamp_min(1e-12))
        label = partition_labels(E_gt - E, delta, k)
        label = torch.where(d > 0, label, torch.full_like(label, k // 2))
        return F.one_hot(label, k).permute(0, 3, 1, 2).float() * 20.0

    return classify
