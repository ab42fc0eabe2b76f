"""ER-Net: classifies which of the k partitions of the epipolar line holds the match (paper Sec. 3.3).

A small U-Net. At its top level a deformable 5x5 kernel is laid along the epipolar line: 25 samples
of the source features spaced δ/2 around the current estimate (so the inner partitions' start, mid
and end points are all sampled, and the kernel reaches one partition into each outer one). The
deformable convolution is a linear layer over those 25 bilinear samples (grid_sample), which is
exactly what a deformable convolution with these offsets computes, without compiled kernels. Each
lower U-Net level samples its (pooled) source features the same way with the same partition width
in its own pixels, which widens the receptive field along the line. Group-wise correlation of the
samples with the reference feature is fed beside the deformable response.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

NUM_SAMPLES = 25  # 5 x 5 deformable kernel


def sample_along_line(feat: torch.Tensor, center: torch.Tensor, direction: torch.Tensor,
                      delta: torch.Tensor, n: int = NUM_SAMPLES):
    """Bilinear samples of feat along each pixel's line.

    feat [B, C, Hs, Ws] (source features); center [B, 2, H, W] pixel coords in feat's frame
    (pixel-centre convention); direction [B, 2, H, W] unit; delta [B, H, W] partition width.
    Returns samples [B, C, n, H, W] and in-image mask [B, n, H, W] (float).
    """
    B, C, Hs, Ws = feat.shape
    _, _, H, W = center.shape
    steps = (torch.arange(n, device=feat.device, dtype=feat.dtype) - (n - 1) / 2) * 0.5  # [n]
    # normalised grid coordinates g = a + b * step, per pixel a and b (few passes over n*H*W)
    scale = torch.tensor([2.0 / Ws, 2.0 / Hs], device=feat.device, dtype=feat.dtype).view(1, 2, 1, 1)
    a = center * scale - 1.0                                  # [B, 2, H, W]
    b = direction * scale * delta.unsqueeze(1)                # [B, 2, H, W]
    grid = torch.empty(B, n, H, W, 2, device=feat.device, dtype=feat.dtype)
    torch.addcmul(a[:, 0].unsqueeze(1), b[:, 0].unsqueeze(1), steps.view(1, n, 1, 1), out=grid[..., 0])
    torch.addcmul(a[:, 1].unsqueeze(1), b[:, 1].unsqueeze(1), steps.view(1, n, 1, 1), out=grid[..., 1])
    inb = (grid.abs().amax(-1) < 1).to(feat.dtype)            # [B, n, H, W]
    # far-off positions (lines leaving the image) are clamped: grid_sample needs finite input
    grid.clamp_(-2.0, 2.0)
    s = F.grid_sample(feat, grid.view(B, n * H, W, 2), mode="bilinear", padding_mode="zeros",
                      align_corners=False)
    return s.view(B, C, n, H, W), inb


def group_correlation(ref: torch.Tensor, samples: torch.Tensor, groups: int) -> torch.Tensor:
    """ref [B, C, H, W], samples [B, C, n, H, W] -> [B, G*n, H, W] (sum over each channel group;
    with unit-length features the groups add up to the cosine similarity)."""
    B, C, n, H, W = samples.shape
    r = ref.view(B, groups, C // groups, 1, H, W)
    s = samples.view(B, groups, C // groups, n, H, W)
    return (r * s).sum(2).reshape(B, groups * n, H, W)


def _conv(cin, cout, stride=1, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2), nn.LeakyReLU(0.1, inplace=True))


class LineLevel(nn.Module):
    """What one U-Net level takes from the epipolar line, projected to out_ch channels:
    the deformable response (linear in the 25 samples), the group correlation with the reference
    feature, and the in-image mask of the samples. Summed projections instead of a concatenation
    (the same linear map, without copying full-resolution tensors)."""

    def __init__(self, feat_ch: int, groups: int, out_ch: int):
        super().__init__()
        self.groups = groups
        self.deform = nn.Conv2d(feat_ch * NUM_SAMPLES, out_ch, 1)  # the deformable 5x5 kernel
        self.corr = nn.Conv2d(groups * NUM_SAMPLES, out_ch, 1, bias=False)
        self.mask = nn.Conv2d(NUM_SAMPLES, out_ch, 1, bias=False)

    def forward(self, ref, src, center, direction, delta):
        """-> (projection [B, out_ch, H, W], correlation [B, G*n, H, W])."""
        s, inb = sample_along_line(src, center, direction, delta)
        B, C, n, H, W = s.shape
        corr = group_correlation(ref, s, self.groups)
        return self.deform(s.view(B, C * n, H, W)) + self.corr(corr) + self.mask(inb), corr


def partition_pooling(k: int, n: int = NUM_SAMPLES) -> torch.Tensor:
    """[k, n]: averages the samples that fall in each partition. Samples are δ/2 apart, so the
    inner partition l spans samples 2l..2l+2 (its start, mid and end points); the outer ones take
    the samples beyond the inner borders."""
    P = torch.zeros(k, n)
    for l in range(1, k - 1):
        P[l, 2 * l:2 * l + 3] = 1.0 / 3.0
    centre = (n - 1) // 2
    lo, hi = centre - (k - 2), centre + (k - 2)  # the inner borders' samples
    P[0, :lo] = 1.0 / max(lo, 1)
    P[k - 1, hi + 1:] = 1.0 / max(n - hi - 1, 1)
    return P


class ERNet(nn.Module):
    """One level's ER-Net.

    forward(ref_pyr, src_pyr, center [B,2,H,W], direction [B,2,H,W], delta [B,H,W], ctx=None)
    -> logits [B, K, H, W]. ref_pyr / src_pyr: from `pyramid(features)`, the level's features at
    U-Net scales 1, 1/2, 1/4. ctx: `context(ref_pyr)`, constant over iterations and sources.
    """

    def __init__(self, feat_ch: int, k: int = 12, widths: tuple[int, int, int] = (16, 24, 32),
                 groups: int = 4):
        super().__init__()
        c0, c1, c2 = widths
        self.k = k
        self.feat_ch = feat_ch
        self.line0 = LineLevel(feat_ch, groups, c0)
        self.line1 = LineLevel(feat_ch, groups, c1)
        self.line2 = LineLevel(feat_ch, groups, c2)
        self.ctx0 = nn.Conv2d(feat_ch, c0, 3, padding=1)
        self.act = nn.LeakyReLU(0.1, inplace=True)
        self.enc0 = _conv(c0, c0)
        self.down1 = nn.Conv2d(c0, c1, 3, 2, 1)
        self.enc1 = _conv(c1, c1)
        self.down2 = nn.Conv2d(c1, c2, 3, 2, 1)
        self.enc2 = nn.Sequential(_conv(c2, c2), _conv(c2, c2))
        self.dec1 = _conv(c2 + c1, c1)
        self.up0 = nn.Conv2d(c1, c0, 1)
        self.dec0 = _conv(c0, c0)
        self.head = nn.Conv2d(c0, k, 1)
        # Skip from the correlation profile straight to the partition logits: the partition whose
        # samples match best wins from the first step on, and the U-Net learns the corrections
        # (occlusions, weak texture, outer decisions). A fixed pooling and one learned gain.
        self.register_buffer("pool", partition_pooling(k), persistent=False)
        self.prior_gain = nn.Parameter(torch.tensor(10.0))
        self.groups = groups

    @staticmethod
    def pyramid(feat: torch.Tensor) -> list[torch.Tensor]:
        """Unit-length features at U-Net scales 1, 1/2, 1/4: computed once per view, and they make
        the correlation a cosine similarity, a matching cue that works before training has
        shaped the features."""
        f0 = F.normalize(feat, dim=1)
        f1 = F.normalize(F.avg_pool2d(f0, 2, ceil_mode=True), dim=1)
        f2 = F.normalize(F.avg_pool2d(f1, 2, ceil_mode=True), dim=1)
        return [f0, f1, f2]

    @staticmethod
    def _down_line(center, direction, delta):
        c = F.avg_pool2d(center, 2, ceil_mode=True) * 0.5
        d = F.avg_pool2d(direction, 2, ceil_mode=True)
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-6)
        dl = F.avg_pool2d(delta.unsqueeze(1), 2, ceil_mode=True)[:, 0]
        return c, d, dl

    def context(self, ref_pyr) -> torch.Tensor:
        return self.ctx0(ref_pyr[0])

    def forward(self, ref_pyr, src_pyr, center, direction, delta, ctx=None):
        r0, r1, r2 = ref_pyr
        s0, s1, s2 = src_pyr
        ctx = self.context(ref_pyr) if ctx is None else ctx
        l0, corr0 = self.line0(r0, s0, center, direction, delta)
        x0 = self.enc0(self.act(l0 + ctx))
        c1, d1, dl1 = self._down_line(center, direction, delta)
        x1 = self.enc1(self.act(self.line1(r1, s1, c1, d1, dl1)[0] + self.down1(x0)))
        c2, d2, dl2 = self._down_line(c1, d1, dl1)
        x2 = self.enc2(self.act(self.line2(r2, s2, c2, d2, dl2)[0] + self.down2(x1)))
        y1 = self.dec1(torch.cat([F.interpolate(x2, size=x1.shape[-2:], mode="nearest"), x1], 1))
        y0 = self.dec0(self.act(F.interpolate(self.up0(y1), size=x0.shape[-2:], mode="nearest") + x0))
        B, _, H, W = corr0.shape
        profile = corr0.view(B, self.groups, NUM_SAMPLES, H, W).sum(1)  # cosine similarity per sample
        prior = torch.einsum("kn,bnhw->bkhw", self.pool, profile)
        return self.head(y0) + self.prior_gain * prior
