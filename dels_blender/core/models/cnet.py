"""C-Net: confidence of a depth map from its entropy map (paper Sec. 3.4)."""
from __future__ import annotations

import torch
import torch.nn as nn


class CNet(nn.Module):
    """entropy [B, 1, H, W] -> confidence [B, 1, H, W] in [0, 1]; 4 conv 3x3, leaky ReLU, sigmoid."""

    def __init__(self, width: int = 16):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(1, width, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(width, width, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(width, width, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(width, 1, 3, padding=1),
        )

    def forward(self, entropy: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(entropy))
