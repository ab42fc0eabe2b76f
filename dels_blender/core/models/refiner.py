"""Sub-pixel refiner (our addition, architecture v4): where along the epipolar line, within
±3 px of the search's final estimate, the match lies.

The search ends in a partition 1 px wide at level 0, and the ER-Net picks the right one only about
a third of the time: ±1 px is several percent of depth wherever the disparity is small (MODEL.md,
"Where the pixels are lost"). The refiner looks once more, with features of its own: the level-0 FPN features are 8 channels
made unit-length, which keeps what partitions 1 px wide need and little of the texture's contrast.
Its own features are three convolutions on the image beside those FPN features, computed once per
view. It samples the source's 25 times, 0.25 px apart around the estimate (the ER-Net's line
sampling with δ = 0.5 px), and feeds their group correlation with the reference feature and the
in-image mask to a few dilated convolutions, which pool the evidence of the neighbouring pixels,
and a soft-argmax over the 25 positions. It runs after the search and changes only the reported
estimate, like the sub-partition offset.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .ernet import NUM_SAMPLES, LineLevel

SAMPLE_STEP = 0.25                      # px between the samples
REACH = (NUM_SAMPLES - 1) / 2 * SAMPLE_STEP  # ±3 px


def _conv(cin: int, cout: int, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=dilation, dilation=dilation),
                         nn.LeakyReLU(0.1, inplace=True))


class SubpixelRefiner(nn.Module):
    """features(image, f0) -> the refiner's unit-length features of a view, [B, C, H, W];
    forward(ref_feat, src_feat, center [B,2,H,W], direction [B,2,H,W]) -> (offset [B,H,W] in px
    along the direction, within ±REACH; logits [B, 25, H, W])."""

    def __init__(self, fpn_ch: int, width: int = 32, feat_ch: int = 16, groups: int = 8):
        super().__init__()
        self.feat = nn.Sequential(_conv(3 + fpn_ch, feat_ch), _conv(feat_ch, feat_ch),
                                  nn.Conv2d(feat_ch, feat_ch, 3, padding=1))
        self.line = LineLevel(feat_ch, groups, width)
        self.ctx = nn.Conv2d(feat_ch, width, 3, padding=1)
        self.act = nn.LeakyReLU(0.1, inplace=True)
        # dilations 1, 2, 4: the evidence of pixels up to 7 px away, which a smooth surface shares
        self.body = nn.Sequential(_conv(width, width), _conv(width, width, 2), _conv(width, width, 4),
                                  _conv(width, width))
        self.head = nn.Conv2d(width, NUM_SAMPLES, 1)
        # the correlation profile goes straight to the logits, as in the ER-Net: the best-matching
        # sample wins from the first step, and the convolutions learn the corrections
        self.prior_gain = nn.Parameter(torch.tensor(5.0))
        steps = (torch.arange(NUM_SAMPLES, dtype=torch.float32) - (NUM_SAMPLES - 1) / 2) * SAMPLE_STEP
        self.register_buffer("steps", steps, persistent=False)

    def features(self, image: torch.Tensor, f0: torch.Tensor) -> torch.Tensor:
        # the FPN's per-image normalisation, so exposure does not matter here either
        mean = image.mean(dim=(1, 2, 3), keepdim=True)
        std = image.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-3)
        x = torch.cat([(image - mean) / std, f0], 1).contiguous(memory_format=torch.channels_last)
        return F.normalize(self.feat(x), dim=1)

    def forward(self, ref_feat, src_feat, center, direction):
        B, _, H, W = center.shape
        delta = torch.full((B, H, W), 2 * SAMPLE_STEP, device=center.device, dtype=center.dtype)
        y, profile = self.line(ref_feat, src_feat, center, direction, delta)
        x = self.body(self.act(y + self.ctx(ref_feat)))
        logits = self.head(x) + self.prior_gain * profile.permute(0, 3, 1, 2)
        offset = (torch.softmax(logits, 1) * self.steps.view(1, -1, 1, 1)).sum(1)
        return offset, logits


def refiner_loss(offset: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 between the refined offset and the true one (px) over `mask`: the pixels whose true
    match lies inside the refiner's reach (beyond it there is nothing to see)."""
    m = mask & (target.abs() < REACH - SAMPLE_STEP)
    return (F.l1_loss(offset, target, reduction="none") * m).sum() / m.sum().clamp_min(1)
