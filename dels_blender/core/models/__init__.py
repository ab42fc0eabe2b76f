"""The learned parts of DELS-MVS: feature pyramid, one ER-Net per level, C-Net."""
from __future__ import annotations

from dataclasses import dataclass, asdict, field

import torch
import torch.nn as nn

from .cnet import CNet
from .ernet import ERNet, sample_along_line
from .fpn import FeaturePyramid

ARCH_VERSION = 3  # 2: correlation-profile skip to the partition logits; 3: level-0 detail branch in the FPN
READABLE_VERSIONS = (2, 3)  # a version-2 file is a version-3 network without the detail branch


@dataclass
class ModelConfig:
    """Architecture hyper-parameters stored inside every weights file."""

    k: int = 12
    feature_widths: tuple[int, int, int] = (8, 16, 32)          # FPN channels at levels 0, 1, 2
    ernet_widths: tuple[tuple[int, int, int], ...] = ((16, 16, 24), (16, 24, 32), (24, 32, 48))
    ernet_groups: tuple[int, int, int] = (4, 8, 8)
    cnet_width: int = 16
    fpn_detail_width: int = 0    # level-0 detail branch width; 0 = none (the shipped model, same as v2)
    version: int = ARCH_VERSION

    def to_dict(self) -> dict:
        d = asdict(self)
        d["feature_widths"] = list(self.feature_widths)
        d["ernet_widths"] = [list(w) for w in self.ernet_widths]
        d["ernet_groups"] = list(self.ernet_groups)
        return d

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        return ModelConfig(k=int(d["k"]), feature_widths=tuple(d["feature_widths"]),
                           ernet_widths=tuple(tuple(w) for w in d["ernet_widths"]),
                           ernet_groups=tuple(d["ernet_groups"]), cnet_width=int(d["cnet_width"]),
                           fpn_detail_width=int(d.get("fpn_detail_width", 0)), version=int(d["version"]))


class DelsNet(nn.Module):
    """Holds fpn, ernets[j] for levels j = 0 (full), 1 (half), 2 (quarter), and cnet."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg or ModelConfig()
        c = self.cfg
        self.fpn = FeaturePyramid(c.feature_widths, c.fpn_detail_width)
        self.ernets = nn.ModuleList([
            ERNet(c.feature_widths[j], c.k, c.ernet_widths[j], c.ernet_groups[j]) for j in range(3)])
        self.cnet = CNet(c.cnet_width)


__all__ = ["DelsNet", "ModelConfig", "ERNet", "CNet", "FeaturePyramid", "sample_along_line", "ARCH_VERSION", "READABLE_VERSIONS"]
