"""Feature pyramid (CasMVSNet-style FPN): features at full, half and quarter resolution."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn_relu(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FeaturePyramid(nn.Module):
    """image [B, 3, H, W] in [0, 1] -> [f0 [B, C0, H, W], f1 [B, C1, H/2, W/2], f2 [B, C2, H/4, W/4]].

    H and W must be divisible by 4.

    detail_width > 0 adds a full-resolution branch (three 3x3 convolutions of that width on the
    image and the level-0 stem) whose output is added to f0: the plain FPN gives f0 only two
    8-channel layers of its own, and level 0's sub-pixel decisions are the search's weakest.
    Its last convolution starts at zero, so a grown network computes what it computed before.
    Tried in session 3 (width 16, 2750 steps): no gain at 640x480, so the shipped model has none
    (MODEL.md, "Session 3").
    """

    def __init__(self, widths: tuple[int, int, int] = (8, 16, 32), detail_width: int = 0):
        super().__init__()
        c0, c1, c2 = widths
        self.widths = widths
        self.detail = None
        if detail_width:
            last = nn.Conv2d(detail_width, c0, 3, padding=1, bias=False)
            nn.init.zeros_(last.weight)
            self.detail = nn.Sequential(conv_bn_relu(c0 + 3, detail_width), conv_bn_relu(detail_width, detail_width),
                                        conv_bn_relu(detail_width, detail_width), last)
        self.conv0 = nn.Sequential(conv_bn_relu(3, c0), conv_bn_relu(c0, c0))
        self.conv1 = nn.Sequential(conv_bn_relu(c0, c1, stride=2), conv_bn_relu(c1, c1), conv_bn_relu(c1, c1))
        self.conv2 = nn.Sequential(conv_bn_relu(c1, c2, stride=2), conv_bn_relu(c2, c2), conv_bn_relu(c2, c2))
        self.inner1 = nn.Conv2d(c1, c2, 1)
        self.inner0 = nn.Conv2d(c0, c2, 1)
        self.out2 = nn.Conv2d(c2, c2, 1, bias=False)
        self.out1 = nn.Conv2d(c2, c1, 3, padding=1, bias=False)
        self.out0 = nn.Conv2d(c2, c0, 3, padding=1, bias=False)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        B, _, H, W = image.shape
        if H % 4 or W % 4:
            raise ValueError(f"image size {W}x{H} must be divisible by 4")
        # per-image normalisation makes features independent of exposure
        mean = image.mean(dim=(1, 2, 3), keepdim=True)
        std = image.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-3)
        # channels last: mkldnn's convolutions are faster in that layout on CPU (0.12 -> 0.08 s
        # at 640x480), and the ER-Nets read the features in it
        x = ((image - mean) / std).contiguous(memory_format=torch.channels_last)
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        i2 = c2
        i1 = F.interpolate(i2, scale_factor=2.0, mode="nearest") + self.inner1(c1)
        i0 = F.interpolate(i1, scale_factor=2.0, mode="nearest") + self.inner0(c0)
        f0 = self.out0(i0)
        if self.detail is not None:
            f0 = f0 + self.detail(torch.cat([x, c0], 1))
        return [f0, self.out1(i1), self.out2(i2)]
