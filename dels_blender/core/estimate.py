"""One reference + one source -> depth, confidence, ΔD: epipolar lines per level, DELS search with
ER-Net as its classifier, the sub-pixel refiner where the weights have one, C-Net on the entropy
map. Shared by the pipeline and by training."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch
import torch.nn.functional as F

from .config import SearchOptions
from .geometry import (EpipolarLines, LineTransfer, epipolar_lines, line_transfer, mean_pool2, relative_pose,
                       scale_intrinsics)
from .models import DelsNet, ERNet
from .models.ernet import line_steps
from .search import SearchResult, dels_search, finish

LEVELS = (2, 1, 0)


@dataclass
class ViewFeatures:
    """FPN features of one view, with each level's U-Net pyramid: pyr[j] = [f, f/2, f/4]; and the
    sub-pixel refiner's features (None without a refiner)."""

    pyr: list[list[torch.Tensor]]
    refine: Optional[torch.Tensor] = None

    @staticmethod
    def compute(net: DelsNet, image: torch.Tensor, refiner: bool = True) -> "ViewFeatures":
        """image [B, 3, H, W] float in [0, 1]. refiner=False leaves out the refiner's features
        (for a search that will not be refined)."""
        pyr = [ERNet.pyramid(f) for f in net.fpn(image)]
        refine = net.refiner.features(image, pyr[0][0]) if refiner and net.refiner is not None else None
        return ViewFeatures(pyr, refine)

    def split(self, n: int) -> tuple["ViewFeatures", "ViewFeatures"]:
        """The features of a stacked batch as (its first n views, the rest): one FPN pass for two sets."""
        r = self.refine
        return (ViewFeatures([[x[:n] for x in p] for p in self.pyr], None if r is None else r[:n]),
                ViewFeatures([[x[n:] for x in p] for p in self.pyr], None if r is None else r[n:]))


def level_lines(K_ref: torch.Tensor, K_src: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                size_ref: tuple[int, int], depth0: torch.Tensor,
                levels: Sequence[int] = LEVELS) -> list[Optional[EpipolarLines]]:
    """Epipolar lines at each level j (K scaled by 2^-j). K [B,3,3], cam_* [B,4,4], depth0 [B] (a constant
    start per view, DELS's) or [B, H, W] at full resolution (a start per pixel, taken nearest at each level)."""
    H, W = size_ref
    rel = relative_pose(cam_ref.double(), cam_src.double())
    out: list[Optional[EpipolarLines]] = [None, None, None]
    for j in levels:
        s = 0.5 ** j
        d0 = depth0
        if depth0.dim() == 3 and j:
            d0 = F.interpolate(depth0[:, None].double(), size=(H >> j, W >> j), mode="nearest")[:, 0]
        out[j] = epipolar_lines(scale_intrinsics(K_ref.double(), s), scale_intrinsics(K_src.double(), s),
                                rel, H >> j, W >> j, d0)
    return out


def network_classifier(net: DelsNet, ref: ViewFeatures, src: ViewFeatures, again: bool = False,
                       others: Optional[Sequence[tuple[ViewFeatures, Sequence[EpipolarLines]]]] = None,
                       all_scales: bool = False):
    """ER-Net as the search's classifier for the pair (ref, src). others: the reference's other sources as
    (their features, their lines per level): the ER-Net's correlation is then averaged over all sources at
    the depths its samples stand for (SearchOptions.multiview); at its top U-Net scale, and with all_scales
    at the 1/2 and 1/4 scales too (SearchOptions.multiview_all_scales)."""
    ernets = net.search_nets(again)[0]
    ctx: dict[int, torch.Tensor] = {}  # reference context per level, constant over iterations
    transfers: dict[int, list[LineTransfer]] = {}   # per level, constant over iterations
    pooled: dict[int, list[tuple[LineTransfer, LineTransfer]]] = {}   # the same at the U-Net's 1/2 and 1/4 scales

    def classify(level: int, L: EpipolarLines, E: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        ernet = ernets[level]
        if level not in ctx:
            ctx[level] = ernet.context(ref.pyr[level])
        center = L.residual_to_point(E)
        views = None
        if others:
            # where this line's samples land in each other source at this level
            if level not in transfers:
                transfers[level] = [line_transfer(L, lines[level], f.pyr[level][0].shape[-2:]) for f, lines in others]
            steps = line_steps(device=E.device, dtype=E.dtype)
            Es = torch.addcmul(E.unsqueeze(-1), delta.unsqueeze(-1), steps)
            views = [(f.pyr[level][0], *t.grid(Es)) for (f, _), t in zip(others, transfers[level])]
        lower = None
        if others and all_scales:
            # the U-Net's 1/2 and 1/4 scales sample the pooled line, 2^s δ apart in this level's pixels
            # (ERNet._down_line keeps δ in the pooled pixels): the pooled pixels' transfers at the pooled residual
            if level not in pooled:
                halves = [t.pooled() for t in transfers[level]]
                pooled[level] = [(h, h.pooled()) for h in halves]
            lower, Ep, dp = [], E, delta
            for sc in (1, 2):
                Ep, dp = mean_pool2(Ep), mean_pool2(dp)
                Es = torch.addcmul(Ep.unsqueeze(-1), dp.unsqueeze(-1) * 2 ** sc, steps)
                lower.append([(f.pyr[level][sc], *tp[sc - 1].grid(Es)) for (f, _), tp in zip(others, pooled[level])])
        return ernet(ref.pyr[level], src.pyr[level], center, L.dir, delta, ctx[level], views, lower)
    return classify


def confidence(net: DelsNet, result: SearchResult, again: bool = False) -> torch.Tensor:
    """C-Net (the second search's own with again=True, where the file has one) on the search's
    entropy map -> [B, H, W]."""
    return net.search_nets(again)[1](result.entropy.unsqueeze(1))[:, 0]


def refiner_offset(net: DelsNet, ref: ViewFeatures, src: ViewFeatures, L0: EpipolarLines,
                   res: SearchResult) -> torch.Tensor:
    """The refiner's offset [B, H, W] (px along the line) of the level-0 estimate res.E."""
    return net.refiner(ref.refine, src.refine, L0.residual_to_point(res.E), L0.dir)[0]


@torch.no_grad()
def refine(net: DelsNet, ref: ViewFeatures, src: ViewFeatures, L0: EpipolarLines, res: SearchResult) -> SearchResult:
    """The search's result with its level-0 estimate moved by the refiner, where the search ended
    inside the line (an outer last choice has no match to refine)."""
    off = refiner_offset(net, ref, src, L0, res)
    E = torch.where(res.valid & ~res.last_outer, L0.clamp_residual(res.E + off.to(res.E.dtype)), res.E)
    return finish(L0, 0, E, res.delta, res.entropy, res.last_outer, res.records)


def estimate_depth(net: DelsNet, ref: ViewFeatures, src: ViewFeatures, lines: Sequence[EpipolarLines],
                   opts: SearchOptions, levels: Sequence[int] = LEVELS, record: bool = False,
                   cancel: Optional[Callable[[], bool]] = None,
                   on_iteration: Optional[Callable[[int, int], None]] = None, again: bool = False,
                   others: Optional[Sequence[tuple[ViewFeatures, Sequence[EpipolarLines]]]] = None):
    """-> (SearchResult, confidence [B, H, W]). again=True: the second search, from a per-pixel start,
    with the second search's own ER-Nets and C-Net where the file has them (DelsNet.search_nets); those
    are trained with partitions centred on the estimate (search.dels_search's `centred`, so that a right
    start can stay), and so run with them. Without them the second search is the first's nets on the
    paper's partitions, as measured in Session 25 (centring alone moved the split by -0.1 within 2 %).
    others: `network_classifier`'s (the multi-view correlation)."""
    centred = again and net.ernets_again is not None
    classify = network_classifier(net, ref, src, again, others, opts.multiview_all_scales)
    res = dels_search(classify, lines, opts, levels=levels, record=record, cancel=cancel, on_iteration=on_iteration,
                      centred=centred)
    if opts.refiner and net.refiner is not None and levels[-1] == 0:
        res = refine(net, ref, src, lines[0], res)
    return res, confidence(net, res, again)
