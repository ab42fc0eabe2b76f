"""Propagation net (our addition, architecture v5): the fused depth map corrected from its context.

What the search leaves wrong at 640x480 is not out of the refiners' reach but without local
evidence: weak-texture and flat pixels and those at depth edges (MODEL.md, "Session 19"). A
matcher that looks along the line cannot settle them; their neighbours on the same surface can.
This small U-Net reads, per reference, the image, the fused depth (log depth less its median, so
the depth range does not matter), the fused confidence and two signs of how far the sources
agree (the share of candidates within 1 % of the fused depth, the spread of their log depths), and
sees up to 1/32 of the resolution, so a surface 20 px across far away from the pixel still counts.
It moves each log depth towards its neighbours' (PropagationNet says how) and returns a new
confidence, the probability that the corrected depth is within 2 % of the truth. Both start (nearly)
as the identity: a freshly grown net changes next to nothing, and training moves it from there.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

IN_CHANNELS = 8
AGREE_TOL = 0.01        # relative depth: a candidate agrees with the fused depth
CONFIDENT_WITHIN = 0.02  # relative depth: what the confidence head predicts
HUBER_BETA = 0.005       # log depth: the depth loss is quadratic within it


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.LeakyReLU(0.1, inplace=True))


def propagation_inputs(image: torch.Tensor, depth: torch.Tensor, confidence: torch.Tensor,
                       cand_depth: torch.Tensor, cand_valid: torch.Tensor):
    """image [B, 3, H, W] in 0..1, fused depth and confidence [B, H, W] (depth 0 = none), the
    candidates' depth and valid masks [B, N, H, W] -> (inputs [B, 8, H, W], the log depth less
    its median [B, H, W] (0 where none), that median [B], valid [B, H, W])."""
    valid = depth > 0
    ld = torch.log(depth.clamp_min(1e-12)).float()
    med = torch.stack([l[v].median() if v.any() else l.new_zeros(()) for l, v in zip(ld, valid)])
    rel = torch.where(valid, ld - med.view(-1, 1, 1), torch.zeros_like(ld))
    cv = cand_valid & (cand_depth > 0)
    n = cv.sum(1).clamp_min(1).float()
    agree = (cv & ((cand_depth - depth.unsqueeze(1)).abs() < AGREE_TOL * depth.unsqueeze(1))).sum(1) / n
    cl = torch.log(cand_depth.clamp_min(1e-12)).float()
    mean = torch.where(cv, cl, torch.zeros_like(cl)).sum(1) / n
    var = torch.where(cv, (cl - mean.unsqueeze(1)) ** 2, torch.zeros_like(cl)).sum(1) / n
    spread = var.sqrt().clamp(0, 1)
    im_mean = image.mean(dim=(1, 2, 3), keepdim=True)
    im_std = image.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-3)
    # the net sees the depth clamped to 400x either side of the median; the propagation moves the true one
    x = torch.cat([(image - im_mean) / im_std, rel.clamp(-6, 6).unsqueeze(1), valid.unsqueeze(1).float(),
                   confidence.float().unsqueeze(1), agree.unsqueeze(1).float(), spread.unsqueeze(1)], 1)
    return x, rel, med, valid


def _neighbours(x: torch.Tensor, d: int, fill: float) -> torch.Tensor:
    """x [B, 1, H, W] -> its 3x3 neighbours at dilation d, [B, 9, H, W] (centre at index 4)."""
    H, W = x.shape[-2:]
    P = F.pad(x, (d, d, d, d), value=fill)
    return torch.cat([P[..., dy:dy + H, dx:dx + W] for dy in (0, d, 2 * d) for dx in (0, d, 2 * d)], 1)


class PropagationNet(nn.Module):
    """forward(inputs [B, 8, H, W], relative log depth [B, H, W], confidence [B, H, W]) -> (the corrected relative log depth
    [B, H, W], confidence logit [B, H, W]); any H, W (padded inside to a multiple of 32).

    The correction is propagation, not regression: at each of the dilations DILATIONS in turn a
    pixel's log depth moves by a gate g in 0..1 towards a weighted mean of its 3x3 neighbours at
    that dilation (softmax weights over the valid ones), g and weights predicted per pixel by the
    U-Net. A depth that moves takes its neighbours' values, which are exact where they are right;
    a regressed correction would add its own noise to every pixel, while the 2 % the metric asks is
    the size of that noise. The gates start near 0 (the identity); together the steps reach 31 px.
    """

    DILATIONS = (1, 2, 4, 8, 16, 1)
    GATE_INIT = -7.0   # sigmoid(-7) = 0.0009: a grown net changes depths by under 0.6 % of a jump

    def __init__(self, width: int = 16):
        super().__init__()
        w = [width, int(width * 1.5), width * 2, width * 3, width * 4, width * 4]
        self.stem = nn.Sequential(_conv(IN_CHANNELS, w[0]), _conv(w[0], w[0]))
        self.down = nn.ModuleList([nn.Sequential(_conv(w[i], w[i + 1], 2), _conv(w[i + 1], w[i + 1]))
                                   for i in range(5)])
        self.up = nn.ModuleList([_conv(w[i + 1] + w[i], w[i]) for i in reversed(range(5))])
        n = len(self.DILATIONS)
        # per step 9 neighbour logits and a gate, then the confidence
        self.head = nn.Conv2d(w[0], 10 * n + 1, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[9 * n:10 * n] = self.GATE_INIT

    def forward(self, x: torch.Tensor, rel: torch.Tensor, confidence: torch.Tensor):
        H, W = x.shape[-2:]
        ph, pw = -H % 32, -W % 32
        skips = [self.stem(F.pad(x, (0, pw, 0, ph), mode="replicate"))]
        for d in self.down:
            skips.append(d(skips[-1]))
        y = skips.pop()
        for u in self.up:
            s = skips.pop()
            y = u(torch.cat([F.interpolate(y, size=s.shape[-2:], mode="bilinear", align_corners=False), s], 1))
        out = self.head(y)[:, :, :H, :W]
        n = len(self.DILATIONS)
        ld, valid = rel.unsqueeze(1).float(), x[:, 4:5]
        for i, d in enumerate(self.DILATIONS):
            nv = _neighbours(valid, d, 0.0)
            w = torch.softmax(out[:, 9 * i:9 * i + 9].masked_fill(nv < 0.5, -1e4), 1)
            mean = (w * _neighbours(ld, d, 0.0)).sum(1, keepdim=True)
            g = torch.sigmoid(out[:, 9 * n + i:9 * n + i + 1])
            ld = torch.where(valid > 0.5, ld + g * (mean - ld), ld)
        prior = torch.logit(confidence.float().clamp(1e-4, 1 - 1e-4))
        return ld[:, 0], prior + out[:, 10 * n]


def propagate(net: PropagationNet, image, depth, confidence, cand_depth, cand_valid):
    """The corrected fused depth and its confidence, [B, H, W] each (0 where the input had none)."""
    x, rel, med, valid = propagation_inputs(image, depth, confidence, cand_depth, cand_valid)
    rel, logit = net(x, rel, confidence)
    new = torch.exp(rel + med.view(-1, 1, 1)).to(depth.dtype)
    return (torch.where(valid, new, torch.zeros_like(depth)),
            torch.where(valid, torch.sigmoid(logit).to(confidence.dtype), torch.zeros_like(confidence)))


def propagation_loss(net: PropagationNet, image, depth, confidence, cand_depth, cand_valid, gt,
                     conf_weight: float = 0.2):
    """Smooth L1 of the corrected log depth against the truth over the pixels with both, plus conf_weight ·
    the BCE of the confidence against "within CONFIDENT_WITHIN". -> (loss, stats dict)."""
    x, rel, med, valid = propagation_inputs(image, depth, confidence, cand_depth, cand_valid)
    rel, logit = net(x, rel, confidence)
    m = valid & (gt > 0)
    pred = rel + med.view(-1, 1, 1)
    diff = pred - torch.log(gt.clamp_min(1e-12))
    err = diff.abs()
    before = (torch.log(depth.clamp_min(1e-12)).float() - torch.log(gt.clamp_min(1e-12))).abs()
    tol = math.log1p(CONFIDENT_WITHIN)
    good = (err < tol).float()
    # L1 with a quadratic centre of HUBER_BETA: an L1 gradient is as large at 0.1 % as at 50 % and
    # would keep every pixel jittering by about the learning rate, the 2 % the metric counts
    l_depth = (F.smooth_l1_loss(diff, torch.zeros_like(diff), beta=HUBER_BETA, reduction="none") * m).sum() / m.sum().clamp_min(1)
    bce = F.binary_cross_entropy_with_logits(logit, good.detach(), reduction="none")
    l_conf = (bce * m).sum() / m.sum().clamp_min(1)
    n = m.sum().clamp_min(1)
    stats = {"l1": l_depth.item(), "bce": l_conf.item(),
             "within2_before": (((before < tol) & m).sum() / n).item(), "within2_after": ((good.bool() & m).sum() / n).item()}
    return l_depth + conf_weight * l_conf, stats
