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


def _row_chunks(B: int, H: int, device: torch.device) -> int:
    """How many pieces to cut a B == 1 sampling into: grid_sample's CPU kernel runs one thread
    per batch item, so a single image would use one core (measured 2x slower on 2 cores)."""
    if device.type != "cpu" or B != 1:
        return 1
    t = torch.get_num_threads()
    while H % t:
        t -= 1
    return t


def line_steps(n: int = NUM_SAMPLES, device=None, dtype=torch.float32) -> torch.Tensor:
    """[n] the samples' positions along the line in partition widths: δ/2 apart around the estimate."""
    return (torch.arange(n, device=device, dtype=dtype) - (n - 1) / 2) * 0.5


def sample_along_line(feat: torch.Tensor, center: torch.Tensor, direction: torch.Tensor,
                      delta: torch.Tensor, n: int = NUM_SAMPLES):
    """Bilinear samples of feat along each pixel's line.

    feat [B, C, Hs, Ws] (source features); center [B, 2, H, W] pixel coords in feat's frame
    (pixel-centre convention); direction [B, 2, H, W] unit; delta [B, H, W] partition width.
    Returns samples [N, C, P, n] and the in-image mask [B, H, W, n] (float): the pixels (B, H, W)
    in their order cut into N pieces of P (see `_row_chunks`), one pixel's n samples of a
    channel contiguous, which is how grid_sample writes them (no copy to another layout).
    """
    Hs, Ws = feat.shape[-2:]
    steps = line_steps(n, feat.device, feat.dtype)
    # normalised grid coordinates g = a + b * step, per pixel a and b
    scale = torch.tensor([2.0 / Ws, 2.0 / Hs], device=feat.device, dtype=feat.dtype)
    a = (center.permute(0, 2, 3, 1) * scale - 1.0).contiguous()                 # [B, H, W, 2]
    b = (direction.permute(0, 2, 3, 1) * (scale * delta.unsqueeze(-1))).contiguous()
    grid = torch.addcmul(a.unsqueeze(3), b.unsqueeze(3), steps.view(n, 1))      # [B, H, W, n, 2]
    # in the image (|a + b step| < 1 in x and y) for steps in an interval (lo, hi) per pixel:
    # two comparisons per sample instead of a pass over the grid
    with torch.no_grad():
        bs = torch.where(b.abs() < 1e-12, torch.full_like(b, 1e-12), b)
        t1, t2 = (-1.0 - a) / bs, (1.0 - a) / bs
        lo = torch.minimum(t1, t2).amax(-1, keepdim=True)                       # [B, H, W, 1]
        hi = torch.maximum(t1, t2).amin(-1, keepdim=True)
        inb = ((steps > lo) & (steps < hi)).to(feat.dtype)                      # [B, H, W, n]
    # far-off positions (lines leaving the image) are clamped: grid_sample needs finite input
    return sample_at_grid(feat, grid.clamp_(-2.0, 2.0)), inb


def sample_at_grid(feat: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of feat [B, C, Hs, Ws] at grid [B, H, W, n, 2] (normalised coordinates, finite)
    -> samples [N, C, P, n]: the pixels cut into N pieces of P rows (`_row_chunks`), which is how
    grid_sample writes them (no copy to another layout). `sample_along_line` samples through it."""
    B, C, Hs, Ws = feat.shape
    _, H, W, n, _ = grid.shape
    t = _row_chunks(B, H, feat.device)
    if t > 1:
        feat = feat.expand(t, C, Hs, Ws)
    s = F.grid_sample(feat, grid.view(B * t, H // t, W * n, 2), mode="bilinear", padding_mode="zeros",
                      align_corners=False)
    return s.view(B * t, C, (H // t) * W, n)


def group_correlation(ref: torch.Tensor, samples: torch.Tensor, groups: int) -> list[torch.Tensor]:
    """ref [B, C, H, W], samples [N, C, P, n] (from `sample_along_line`) -> per channel group
    [N, P, n]: the dot product of the samples with the reference feature over the group's
    channels (with unit-length features the groups add up to the cosine similarity)."""
    N, C, P, n = samples.shape
    cg = C // groups
    # unbind, not indexing: its backward stacks the channel gradients once, where indexing
    # would build a full-size zero gradient per channel (measured 2x slower training steps)
    s, r = samples.unbind(1), ref.unbind(1)
    out = []
    for g in range(groups):
        acc = None
        for c in range(g * cg, (g + 1) * cg):
            rc = r[c].reshape(N, P, 1)
            acc = rc * s[c] if acc is None else torch.addcmul(acc, rc, s[c])
        out.append(acc)
    return out


def _conv(cin, cout, stride=1, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2), nn.LeakyReLU(0.1, inplace=True))


class LineLevel(nn.Module):
    """What one U-Net level takes from the epipolar line, projected to out_ch channels:
    the deformable response (linear in the 25 samples), the group correlation with the reference
    feature, and the in-image mask of the samples. Summed projections instead of a concatenation:
    the same linear map as 1x1 convolutions over the concatenated inputs (and the same
    parameters), as matrix products over the samples in the layout grid_sample wrote them."""

    def __init__(self, feat_ch: int, groups: int, out_ch: int):
        super().__init__()
        self.groups = groups
        self.deform = nn.Conv2d(feat_ch * NUM_SAMPLES, out_ch, 1)  # the deformable 5x5 kernel
        self.corr = nn.Conv2d(groups * NUM_SAMPLES, out_ch, 1, bias=False)
        self.mask = nn.Conv2d(NUM_SAMPLES, out_ch, 1, bias=False)

    def forward(self, ref, src, center, direction, delta, others=None):
        """-> (projection [B, out_ch, H, W] channels last, correlation profile [B, H, W, n]:
        the cosine similarity of each sample to the reference feature).

        others: the other sources of the reference, as (features, grid [B, H, W, n, 2], in-image mask
        [B, H, W, n]): where the points of this line's samples land in them (geometry.LineTransfer.grid).
        The correlation (and so the profile) is then the mean over every source in whose image the sample
        lies, this one included: the multi-view matching cost of classical MVS, which the single pair's
        cosine is a noisy sample of (MODEL.md, Session 29). The deformable response stays this source's."""
        s, inb = sample_along_line(src, center, direction, delta)
        N, C, P, n = s.shape
        B, H, W, _ = inb.shape
        G = self.groups
        corr = group_correlation(ref, s, G)
        if others:
            # out of place where autograd needs them: count (the products use it) and the quotients
            count = inb.view(N, P, n)
            corr = [c * count for c in corr]   # zero where the sample left the image anyway
            for feat, grid, mk in others:
                sk = sample_at_grid(feat, grid)
                mk = mk.view(N, P, n)
                for g, ck in enumerate(group_correlation(ref, sk, G)):
                    corr[g].addcmul_(ck, mk)
                count = count + mk
                del sk
            count = count.clamp(min=1.0)
            corr = [c / count for c in corr]
        o = self.deform.out_channels
        w_def = self.deform.weight.view(o, C, n)
        w_cor = self.corr.weight.view(o, G, n)
        # one matrix product per channel (per group) over that channel's n samples
        y = torch.addmm(self.deform.bias, inb.reshape(B * H * W, n), self.mask.weight.view(o, n).t())
        y = y.view(N, P, o)
        # accumulated in place (y itself is not needed by autograd: the sum's gradient is 1)
        for c, sc in enumerate(s.unbind(1)):
            y.baddbmm_(sc, w_def[:, c].t().expand(N, n, o))
        profile = None
        for g in range(G):
            y.baddbmm_(corr[g], w_cor[:, g].t().expand(N, n, o))
            profile = corr[g] if profile is None else profile + corr[g]
        return y.view(B, H, W, o).permute(0, 3, 1, 2), profile.view(B, H, W, n)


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
        shaped the features. Channels last, as the whole ER-Net runs (mkldnn's convolutions
        on 2 CPU threads are 2-7x faster in that layout)."""
        f0 = F.normalize(feat.contiguous(memory_format=torch.channels_last), dim=1)
        f1 = F.normalize(F.avg_pool2d(f0, 2, ceil_mode=True), dim=1)
        f2 = F.normalize(F.avg_pool2d(f1, 2, ceil_mode=True), dim=1)
        return [f0, f1, f2]

    @staticmethod
    def _down_line(center, direction, delta):
        c = F.avg_pool2d(center, 2, ceil_mode=True) * 0.5
        d = F.avg_pool2d(direction, 2, ceil_mode=True)
        d = d / torch.hypot(d[:, 0:1], d[:, 1:2]).clamp_min(1e-6)
        dl = F.avg_pool2d(delta.unsqueeze(1), 2, ceil_mode=True)[:, 0]
        return c, d, dl

    def context(self, ref_pyr) -> torch.Tensor:
        return self.ctx0(ref_pyr[0])

    def forward(self, ref_pyr, src_pyr, center, direction, delta, ctx=None, others=None, lower=None):
        """others: `LineLevel.forward`'s, for the top scale (None: the paper's single pair). lower: the same
        for the U-Net scales 1/2 and 1/4, as [others at 1/2, others at 1/4] (None: those scales stay the pair's)."""
        r0, r1, r2 = ref_pyr
        s0, s1, s2 = src_pyr
        o1, o2 = lower if lower else (None, None)
        ctx = self.context(ref_pyr) if ctx is None else ctx
        l0, profile0 = self.line0(r0, s0, center, direction, delta, others)
        x0 = self.enc0(self.act(l0 + ctx))
        c1, d1, dl1 = self._down_line(center, direction, delta)
        x1 = self.enc1(self.act(self.line1(r1, s1, c1, d1, dl1, o1)[0] + self.down1(x0)))
        c2, d2, dl2 = self._down_line(c1, d1, dl1)
        x2 = self.enc2(self.act(self.line2(r2, s2, c2, d2, dl2, o2)[0] + self.down2(x1)))
        y1 = self.dec1(torch.cat([F.interpolate(x2, size=x1.shape[-2:], mode="nearest"), x1], 1))
        y0 = self.dec0(self.act(F.interpolate(self.up0(y1), size=x0.shape[-2:], mode="nearest") + x0))
        # the correlation profile [B, H, W, n] pooled per partition -> [B, K, H, W] channels last
        prior = torch.matmul(profile0, self.pool.t()).permute(0, 3, 1, 2)
        return self.head(y0) + self.prior_gain * prior
