"""The learned parts of DELS-MVS: feature pyramid, one ER-Net per level, C-Net, and the optional
sub-pixel refiner and propagation net (our additions)."""
from __future__ import annotations

from dataclasses import dataclass, asdict

import torch.nn as nn

from .cnet import CNet
from .ernet import ERNet, sample_along_line
from .fpn import FeaturePyramid
from .propagation import PropagationNet
from .refiner import SubpixelRefiner

# 2: correlation-profile skip to the partition logits; 3: level-0 detail branch in the FPN;
# 4: the sub-pixel refiner after the search; 5: the propagation net on the fused depth map;
# 6: the propagation net's steps (their dilations), its choice among the candidates and its planar options;
# 7: more than one propagation pass, each a net of its own on the previous one's depth map;
# 8: ER-Nets and a C-Net of the second search's own, trained on per-pixel starts
ARCH_VERSION = 8
READABLE_VERSIONS = (2, 3, 4, 5, 6, 7, 8)  # an older file is a version-8 network without the parts it predates


@dataclass
class ModelConfig:
    """Architecture hyper-parameters stored inside every weights file."""

    k: int = 12
    feature_widths: tuple[int, int, int] = (8, 16, 32)          # FPN channels at levels 0, 1, 2
    ernet_widths: tuple[tuple[int, int, int], ...] = ((16, 16, 24), (16, 24, 32), (24, 32, 48))
    ernet_groups: tuple[int, int, int] = (4, 8, 8)
    cnet_width: int = 16
    fpn_detail_width: int = 0    # level-0 detail branch width; 0 = none (the shipped model, same as v2)
    refiner_width: int = 0       # sub-pixel refiner width; 0 = none (files before version 4)
    propagation_width: int = 0   # propagation net width; 0 = none (files before version 5)
    propagation_dilations: tuple[int, ...] = PropagationNet.DILATIONS  # its steps (the v5 ones before v6)
    propagation_candidates: int = 0  # how many sources' depths it chooses among first; 0 = none (before v6)
    propagation_planar: bool = False  # whether its steps may also extend each direction's slope (v6)
    propagation_passes: int = 1  # how many propagation nets run in turn, each on the last one's depth (v7)
    second_search_nets: bool = False  # whether the second search has ER-Nets and a C-Net of its own (v8)
    version: int = ARCH_VERSION

    def to_dict(self) -> dict:
        d = asdict(self)
        d["feature_widths"] = list(self.feature_widths)
        d["ernet_widths"] = [list(w) for w in self.ernet_widths]
        d["ernet_groups"] = list(self.ernet_groups)
        d["propagation_dilations"] = list(self.propagation_dilations)
        return d

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        return ModelConfig(k=int(d["k"]), feature_widths=tuple(d["feature_widths"]),
                           ernet_widths=tuple(tuple(w) for w in d["ernet_widths"]),
                           ernet_groups=tuple(d["ernet_groups"]), cnet_width=int(d["cnet_width"]),
                           fpn_detail_width=int(d.get("fpn_detail_width", 0)),
                           refiner_width=int(d.get("refiner_width", 0)),
                           propagation_width=int(d.get("propagation_width", 0)),
                           propagation_dilations=tuple(int(x) for x in d.get("propagation_dilations", PropagationNet.DILATIONS)),
                           propagation_candidates=int(d.get("propagation_candidates", 0)),
                           propagation_planar=bool(d.get("propagation_planar", False)),
                           propagation_passes=int(d.get("propagation_passes", 1)),
                           second_search_nets=bool(d.get("second_search_nets", False)),
                           version=int(d["version"]))


class DelsNet(nn.Module):
    """Holds fpn, ernets[j] for levels j = 0 (full), 1 (half), 2 (quarter), cnet, refiner,
    propagation (None without one) and propagation_next, the nets of the passes after the first
    (empty with one pass or none); ernets_again and cnet_again, the second search's own (None
    without them: the second search then uses ernets and cnet)."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg or ModelConfig()
        c = self.cfg
        self.fpn = FeaturePyramid(c.feature_widths, c.fpn_detail_width)
        make_ernets = lambda: nn.ModuleList([  # noqa: E731
            ERNet(c.feature_widths[j], c.k, c.ernet_widths[j], c.ernet_groups[j]) for j in range(3)])
        self.ernets = make_ernets()
        self.cnet = CNet(c.cnet_width)
        self.refiner = (SubpixelRefiner(c.feature_widths[0], c.refiner_width)
                        if c.refiner_width else None)
        make = lambda: PropagationNet(c.propagation_width, c.propagation_dilations, c.propagation_candidates,  # noqa: E731
                                      c.propagation_planar)
        self.propagation = make() if c.propagation_width else None
        self.propagation_next = nn.ModuleList([make() for _ in range(c.propagation_passes - 1)] if c.propagation_width else [])
        self.ernets_again = make_ernets() if c.second_search_nets else None
        self.cnet_again = CNet(c.cnet_width) if c.second_search_nets else None

    def search_nets(self, again: bool = False) -> tuple[nn.ModuleList, CNet]:
        """(ER-Nets, C-Net) of the first search, or of the second (again=True) where the file has its own."""
        if again and self.ernets_again is not None:
            return self.ernets_again, self.cnet_again
        return self.ernets, self.cnet

    def propagation_passes(self) -> list[PropagationNet]:
        """The propagation nets in the order they run (empty without a propagation net)."""
        return [self.propagation, *self.propagation_next] if self.propagation is not None else []


__all__ = ["DelsNet", "ModelConfig", "ERNet", "CNet", "FeaturePyramid", "SubpixelRefiner", "PropagationNet", "sample_along_line", "ARCH_VERSION", "READABLE_VERSIONS"]
