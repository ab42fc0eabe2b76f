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


def sorted_candidates(cand_depth: torch.Tensor, cand_ok: torch.Tensor, cand_confidence: torch.Tensor, count: int):
    """The first `count` candidates per pixel in order of depth, the missing ones last (so that the
    net's inputs do not depend on the order of the sources, nor on their number) -> (depth, ok,
    confidence), [B, count, H, W] each, padded with empty ones where fewer."""
    B, N, H, W = cand_depth.shape
    if N < count:
        pad = cand_depth.new_zeros(B, count - N, H, W)
        cand_depth, cand_ok = torch.cat([cand_depth, pad], 1), torch.cat([cand_ok, pad.bool()], 1)
        cand_confidence = torch.cat([cand_confidence, pad.to(cand_confidence.dtype)], 1)
    key = torch.where(cand_ok, cand_depth, torch.full_like(cand_depth, float("inf")))
    order = key.argsort(1)[:, :count]
    return cand_depth.gather(1, order), cand_ok.gather(1, order), cand_confidence.gather(1, order)


def propagation_inputs(image: torch.Tensor, depth: torch.Tensor, confidence: torch.Tensor,
                       cand_depth: torch.Tensor, cand_valid: torch.Tensor,
                       cand_confidence: torch.Tensor | None = None, candidates: int = 0):
    """image [B, 3, H, W] in 0..1, fused depth and confidence [B, H, W] (depth 0 = none), the
    candidates' depth, valid masks (and confidences) [B, N, H, W] -> (inputs [B, 8 + 3 candidates,
    H, W], the log depth less its median [B, H, W] (0 where none), that median [B], valid [B, H, W],
    the first `candidates` candidates' log depths less the median and their ok masks [B, candidates,
    H, W] (None without candidates))."""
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
    if not candidates:
        return x, rel, med, valid, None, None
    if cand_confidence is None:
        raise ValueError("this propagation net chooses among the candidates: pass their confidences")
    cd, ok, cc = sorted_candidates(cand_depth, cv, cand_confidence, candidates)
    crel = torch.where(ok, torch.log(cd.clamp_min(1e-12)).float() - med.view(-1, 1, 1, 1), torch.zeros_like(cd).float())
    x = torch.cat([x, crel.clamp(-6, 6), ok.float(), torch.where(ok, cc.float(), torch.zeros_like(crel))], 1)
    return x, rel, med, valid, crel, ok


def _neighbours(x: torch.Tensor, d: int, fill: float) -> torch.Tensor:
    """x [B, 1, H, W] -> its 3x3 neighbours at dilation d, [B, 9, H, W] (centre at index 4)."""
    H, W = x.shape[-2:]
    P = F.pad(x, (d, d, d, d), value=fill)
    return torch.cat([P[..., dy:dy + H, dx:dx + W] for dy in (0, d, 2 * d) for dx in (0, d, 2 * d)], 1)


def head_layout(steps: int, candidates: int, planar: bool) -> dict[str, tuple[int, int]]:
    """Where each group of the head's output rows starts and how many rows it has, in order: per
    step 9 neighbour logits, per step a gate, the confidence, then (v6) the candidates' logits and
    the gate of the choice among them, and per step 8 logits of the planar options."""
    sizes = [("logits", 9 * steps), ("gates", steps), ("confidence", 1),
             ("choice", candidates + 1 if candidates else 0), ("planar", 8 * steps if planar else 0)]
    out, start = {}, 0
    for name, size in sizes:
        out[name] = (start, size)
        start += size
    return out


class PropagationNet(nn.Module):
    """forward(inputs [B, 8, H, W], relative log depth [B, H, W], confidence [B, H, W]) -> (the corrected relative log depth
    [B, H, W], confidence logit [B, H, W]); any H, W (padded inside to a multiple of 32).

    The correction is propagation, not regression: at each of the dilations DILATIONS in turn a
    pixel's log depth moves by a gate g in 0..1 towards a weighted mean of its 3x3 neighbours at
    that dilation (softmax weights over the valid ones), g and weights predicted per pixel by the
    U-Net. A depth that moves takes its neighbours' values, which are exact where they are right;
    a regressed correction would add its own noise to every pixel, while the 2 % the metric asks is
    the size of that noise. The gates start near 0 (the identity); together the steps of DILATIONS
    reach 31 px. Since v6 the file may also give longer step sequences, a first choice among the
    sources' own depths (`candidates`), and `planar` options: each direction's line through its next
    two neighbours extended to the pixel, so a slanted surface filled from one side keeps its slope
    instead of levelling off at the value of its edge.
    """

    DILATIONS = (1, 2, 4, 8, 16, 1)  # the steps of every file before architecture v6
    GATE_INIT = -7.0   # sigmoid(-7) = 0.0009: a grown net changes depths by under 0.6 % of a jump

    PLANAR_INIT = -6.0  # an extrapolated option's logit in a grown net: e^-6 of the weight of a neighbour at 0

    def __init__(self, width: int = 16, dilations: tuple[int, ...] = DILATIONS, candidates: int = 0,
                 planar: bool = False):
        super().__init__()
        self.dilations = tuple(int(d) for d in dilations)
        self.candidates = int(candidates)
        self.planar = bool(planar)
        w = [width, int(width * 1.5), width * 2, width * 3, width * 4, width * 4]
        self.stem = nn.Sequential(_conv(IN_CHANNELS + 3 * self.candidates, w[0]), _conv(w[0], w[0]))
        self.down = nn.ModuleList([nn.Sequential(_conv(w[i], w[i + 1], 2), _conv(w[i + 1], w[i + 1]))
                                   for i in range(5)])
        self.up = nn.ModuleList([_conv(w[i + 1] + w[i], w[i]) for i in reversed(range(5))])
        self.layout = head_layout(len(self.dilations), self.candidates, self.planar)
        self.head = nn.Conv2d(w[0], sum(size for _, size in self.layout.values()), 3, padding=1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.zero_()
            (g0, gn), (c0, cn), (p0, pn) = self.layout["gates"], self.layout["choice"], self.layout["planar"]
            self.head.bias[g0:g0 + gn] = self.GATE_INIT
            if cn:
                self.head.bias[c0 + cn - 1] = self.GATE_INIT  # the choice's gate, after its logits
            self.head.bias[p0:p0 + pn] = self.PLANAR_INIT

    def forward(self, x: torch.Tensor, rel: torch.Tensor, confidence: torch.Tensor,
                cand_rel: torch.Tensor | None = None, cand_ok: torch.Tensor | None = None):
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
        n, c = len(self.dilations), self.candidates
        # one split, not a slice per step: each slice's backward would write a zero gradient of the
        # whole head output, and that cost grows with the square of the number of steps
        logits, gates, conf_logit, choice, planar = out.split([size for _, size in self.layout.values()], 1)
        logits, gates = logits.unflatten(1, (n, 9)).unbind(1), gates.unbind(1)
        planar = planar.unflatten(1, (n, 8)).unbind(1) if self.planar else None
        ld, valid = rel.unsqueeze(1).float(), x[:, 4:5]
        if c:  # first a choice among the sources' own depths, where the fusion picked a wrong one
            cl, cg = choice.split([c, 1], 1)
            w = torch.softmax(cl.masked_fill(~cand_ok, -1e4), 1)
            pick = (w * cand_rel).sum(1, keepdim=True)
            g = torch.sigmoid(cg) * cand_ok.any(1, keepdim=True)
            ld = torch.where(valid > 0.5, ld + g * (pick - ld), ld)
        for i, d in enumerate(self.dilations):
            nv = _neighbours(valid, d, 0.0)
            lg, nb = logits[i].masked_fill(nv < 0.5, -1e4), _neighbours(ld, d, 0.0)
            if planar is not None:  # each direction's line through the next two neighbours, extended to the pixel:
                # a slanted or curved surface filled from one side keeps its slope instead of levelling off
                far, fv = _neighbours(ld, 2 * d, 0.0), _neighbours(valid, 2 * d, 0.0) * nv
                ring = [k for k in range(9) if k != 4]
                lg = torch.cat([lg, planar[i].masked_fill(fv[:, ring] < 0.5, -1e4)], 1)
                nb = torch.cat([nb, 2 * nb[:, ring] - far[:, ring]], 1)
            w = torch.softmax(lg, 1)
            mean = (w * nb).sum(1, keepdim=True)
            g = torch.sigmoid(gates[i]).unsqueeze(1)
            ld = torch.where(valid > 0.5, ld + g * (mean - ld), ld)
        prior = torch.logit(confidence.float().clamp(1e-4, 1 - 1e-4))
        return ld[:, 0], prior + conf_logit[:, 0]


def propagate(net, image, depth, confidence, cand_depth, cand_valid, cand_confidence=None):
    """The corrected fused depth and its confidence, [B, H, W] each (0 where the input had none);
    `net` a PropagationNet or the list of a file's passes (DelsNet.propagation_passes), each run
    on the depth the one before left, with the fused confidence and the candidates as they were (the
    confidence returned is the last pass's); cand_confidence [B, N, H, W] is needed by a net that
    chooses among the candidates."""
    nets = [net] if isinstance(net, PropagationNet) else list(net)
    conf = confidence
    for p in nets:
        x, rel, med, valid, crel, cok = propagation_inputs(image, depth, confidence, cand_depth, cand_valid,
                                                           cand_confidence, p.candidates)
        rel, logit = p(x, rel, confidence, crel, cok)
        new = torch.exp(rel + med.view(-1, 1, 1)).to(depth.dtype)
        depth = torch.where(valid, new, torch.zeros_like(depth))
        conf = torch.where(valid, torch.sigmoid(logit).to(confidence.dtype), torch.zeros_like(confidence))
    return depth, conf


def propagation_loss(net: PropagationNet, image, depth, confidence, cand_depth, cand_valid, gt,
                     cand_confidence=None, conf_weight: float = 0.2):
    """Smooth L1 of the corrected log depth against the truth over the pixels with both, plus conf_weight ·
    the BCE of the confidence against "within CONFIDENT_WITHIN". -> (loss, stats dict)."""
    x, rel, med, valid, crel, cok = propagation_inputs(image, depth, confidence, cand_depth, cand_valid,
                                                       cand_confidence, net.candidates)
    rel, logit = net(x, rel, confidence, crel, cok)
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
