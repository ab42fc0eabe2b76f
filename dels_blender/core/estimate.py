"""One reference + one source -> depth, confidence, ΔD: epipolar lines per level, DELS search with
ER-Net as its classifier, C-Net on the entropy map. Shared by the pipeline and by training."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch

from .config import SearchOptions
from .geometry import EpipolarLines, epipolar_lines, relative_pose, scale_intrinsics
from .models import DelsNet, ERNet
from .search import SearchResult, dels_search

LEVELS = (2, 1, 0)


@dataclass
class ViewFeatures:
    """FPN features of one view, with each level's U-Net pyramid: pyr[j] = [f, f/2, f/4]."""

    pyr: list[list[torch.Tensor]]

    @staticmethod
    def compute(net: DelsNet, image: torch.Tensor) -> "ViewFeatures":
        """image [B, 3, H, W] float in [0, 1]."""
        feats = net.fpn(image)
        return ViewFeatures([ERNet.pyramid(f) for f in feats])


def level_lines(K_ref: torch.Tensor, K_src: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                size_ref: tuple[int, int], depth0: torch.Tensor,
                levels: Sequence[int] = LEVELS) -> list[Optional[EpipolarLines]]:
    """Epipolar lines at each level j (K scaled by 2^-j). K [B,3,3], cam_* [B,4,4], depth0 [B]."""
    H, W = size_ref
    rel = relative_pose(cam_ref.double(), cam_src.double())
    out: list[Optional[EpipolarLines]] = [None, None, None]
    for j in levels:
        s = 0.5 ** j
        out[j] = epipolar_lines(scale_intrinsics(K_ref.double(), s), scale_intrinsics(K_src.double(), s),
                                rel, H >> j, W >> j, depth0)
    return out


def network_classifier(net: DelsNet, ref: ViewFeatures, src: ViewFeatures):
    ctx: dict[int, torch.Tensor] = {}  # reference context per level, constant over iterations

    def classify(level: int, L: EpipolarLines, E: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        ernet = net.ernets[level]
        if level not in ctx:
            ctx[level] = ernet.context(ref.pyr[level])
        center = L.residual_to_point(E)
        return ernet(ref.pyr[level], src.pyr[level], center, L.dir, delta, ctx[level])
    return classify


def confidence(net: DelsNet, result: SearchResult) -> torch.Tensor:
    """C-Net on the search's entropy map -> [B, H, W]."""
    return net.cnet(result.entropy.unsqueeze(1))[:, 0]


def estimate_depth(net: DelsNet, ref: ViewFeatures, src: ViewFeatures, lines: Sequence[EpipolarLines],
                   opts: SearchOptions, levels: Sequence[int] = LEVELS, record: bool = False,
                   cancel: Optional[Callable[[], bool]] = None,
                   on_iteration: Optional[Callable[[int, int], None]] = None):
    """-> (SearchResult, confidence [B, H, W])."""
    res = dels_search(network_classifier(net, ref, src), lines, opts, levels=levels, record=record,
                      cancel=cancel, on_iteration=on_iteration)
    return res, confidence(net, res)
