"""Train ER-Net (and C-Net) on synthetic scenes; resumable from the committed checkpoint.

    python -m training.train --minutes 60            # continue from the committed checkpoint
    python -m training.train --fresh --steps 100     # start over (random weights)

Ctrl-C or SIGTERM ends the step in flight, saves weights and optimiser state of that step, and exits.

As in the paper: ADAM, batch of (reference, random source) pairs with a random constant initial
depth, cross-entropy of every DELS iteration against the ground-truth partition (Iverson-bracket
formula), no gradient through the previous iteration, levels trained progressively (2, then 2+1,
then all). C-Net: BCE against |p_gt - p| < γ = 0.6 px on the detached entropy map; it is trained
beside ER-Net from stage 3 on (its input is detached, so it cannot affect ER-Net), and alone at
the end (`--cnet-only`), as the paper trains it after ER-Net. The sub-pixel refiner (our addition,
architecture v4) is trained last and alone (`--refiner-only`, `--grow-refiner WIDTH` adds it to a file
without one): the frozen search at the paper's inference iterations, then an L1 loss between the
refiner's offset and the true match along the line. The second search (pipeline, SearchOptions.second_search)
starts each pixel at the first round's depth map, which the first search's nets never saw:
`--second-search-only` trains nets of its own (architecture v8, grown as copies of the first search's)
on pairs whose start is such a map (pairs.pixel_start), with the shipped recipe's loss, crops, camera
noise and iterations, everything else frozen.

The defaults are the recipe of the shipped run (since session 8), so `--minutes N` alone continues
it unchanged: the references are 160x128 windows of scenes rendered at 1, 1, 2 and 4 times that
size in turn (`--render-scales 1,1,2,4`), with their whole sources, so the fine levels learn the
pixel scale of 640x480 photos at the cost of a 160x128 reference; each source camera is turned by
up to 4 px (`--pose-noise 4`, labels follow the true match); and level 0 runs a third iteration
(`--iterations 3,2,4`) so that it also learns ε = 0.5 px, while inference keeps the paper's 2,2,4.

The shipped weights go to dels_blender/core/weights/dels_mvs.safetensors; the optimiser state and
step counter to training/checkpoint/train_state.pt beside them (not shipped in the add-on).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from dels_blender.core.config import SearchOptions, parse_iterations
from dels_blender.core.estimate import LEVELS, ViewFeatures, estimate_depth, level_lines, refiner_offset
from dels_blender.core.models import DelsNet, ModelConfig, PropagationNet
from dels_blender.core.models.refiner import REACH, SAMPLE_STEP, refiner_loss
from dels_blender.core.search import partition_labels
from dels_blender.core.weights_io import BUNDLED, load_weights, save_weights, weights_info

from .pairs import level_depths, make_batch, sample_pair

# the search's figures of a step; a multi-view step (--multiview) logs them apart, with "_mv"
SEARCH_FIGURES = ("acc", "epi<1px", "rel<2%")
# the refiner's figures of a --refiner-only step, logged apart the same way
REFINER_FIGURES = ("r_loss", "near", "epi<q_before", "epi<q_after")
# the figures a multi-view step logs apart
STEP_FIGURES = SEARCH_FIGURES + REFINER_FIGURES

HERE = os.path.dirname(os.path.abspath(__file__))
STATE = os.path.join(HERE, "checkpoint", "train_state.pt")
LOG = os.path.join(HERE, "logs", "train.jsonl")
SNAPSHOTS = os.path.join(HERE, "checkpoint", "snapshots")
GAMMA = 0.6  # px, C-Net ground truth

# progressive levels: (first step of the stage, levels searched)
STAGES = ((0, (2,)), (300, (2, 1)), (600, (2, 1, 0)))


def stage_levels(step: int) -> tuple[int, ...]:
    lv = STAGES[0][1]
    for start, levels in STAGES:
        if step >= start:
            lv = levels
    return lv


def _render_scene(seed: int, views: int, width: int, height: int):
    """One training scene (module level, so that worker processes can run it)."""
    from . import synth
    return synth.make_scene(seed, num_views=views, width=width, height=height)


def _quiet_worker():
    # a worker is one of many: one thread each, or they oversubscribe the cores the step needs
    torch.set_num_threads(1)


class ScenePool:
    """A pool of synthetic scenes refreshed a few at a time: generation is cheaper than a step but
    not free, so each scene is reused for several steps (different sources and start depths).

    workers > 0 renders scenes in that many processes while the steps run (for a GPU, where a step
    is much cheaper than a scene): the pool is filled in parallel, and each refresh swaps in the
    scenes finished since the last one, at most `n` of them, without waiting. Which scene a seed
    gives is the same either way; when it arrives depends on the machine, so runs with workers
    are not step-for-step reproducible."""

    def __init__(self, size: int, seed0: int, width: int, height: int, views: int,
                 render_scales: tuple[int, ...] = (1,), pose_noise_px: float = 0.0, workers: int = 0,
                 per_pixel_start: bool = False):
        self.size, self.width, self.height, self.views = size, width, height, views
        self.render_scales = tuple(render_scales)
        self.pose_noise_px = pose_noise_px
        self.per_pixel_start = per_pixel_start
        self.next_seed = seed0
        self.executor, self.pending = None, []
        if workers > 0:
            import concurrent.futures
            import multiprocessing
            # spawn: the parent holds torch (and maybe CUDA) state that a fork must not copy
            self.executor = concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=multiprocessing.get_context("spawn"), initializer=_quiet_worker)
            first = [self._submit() for _ in range(size)]
            self.scenes = [f.result() for f in first]
            self.pending = [self._submit() for _ in range(workers)]
        else:
            self.scenes = [self._make() for _ in range(size)]

    def _job(self):
        # scene i is rendered at render_scales[i % len] times the training size, and its references
        # are cropped back to width x height: the fine levels learn the pixel scale they are used at
        f = self.render_scales[self.next_seed % len(self.render_scales)]
        job = (self.next_seed, self.views, self.width * f, self.height * f)
        self.next_seed += 1
        return job

    def _make(self):
        return _render_scene(*self._job())

    def _submit(self):
        return self.executor.submit(_render_scene, *self._job())

    def refresh(self, n: int, rng: np.random.Generator):
        if self.executor is None:
            for _ in range(n):
                self.scenes[int(rng.integers(len(self.scenes)))] = self._make()
            return
        done = [f for f in self.pending if f.done()][:n]
        for f in done:
            self.pending.remove(f)
            self.scenes[int(rng.integers(len(self.scenes)))] = f.result()
            self.pending.append(self._submit())

    def close(self):
        if self.executor is not None:
            # cancel_futures drops the scenes not yet started; the running ones finish unread
            self.executor.shutdown(wait=False, cancel_futures=True)
            self.executor, self.pending = None, []

    def pairs(self, n: int, rng: np.random.Generator, other_sources: int = 0) -> list[dict]:
        # one batch, one render scale: the whole sources of a batch are stacked
        first = self.scenes[int(rng.integers(len(self.scenes)))]
        same = [sc for sc in self.scenes if sc.views[0].image.shape == first.views[0].image.shape]
        return [sample_pair(same[int(rng.integers(len(same)))].views, rng, crop=(self.height, self.width),
                            pose_noise_px=self.pose_noise_px, per_pixel_start=self.per_pixel_start,
                            other_sources=other_sources)
                for _ in range(n)]


def er_loss(records, lines, gt_levels, visible_levels, k: int):
    """Sum over iterations of the mean CE against the ground-truth partition; also accuracy."""
    total, n_terms, correct, count = torch.zeros(()), 0, 0.0, 0.0
    for rec in records:
        L = lines[rec.level]
        d = gt_levels[rec.level]
        E_gt = L.depth_to_residual(d.clamp_min(1e-12))
        m = (d > 0) & visible_levels[rec.level] & L.valid & torch.isfinite(E_gt)
        if m.sum() == 0:
            continue
        label = partition_labels(E_gt - rec.E_prev, rec.delta, k)
        ce = F.cross_entropy(rec.logits, label, reduction="none")
        total = total + (ce * m).sum() / m.sum()
        n_terms += 1
        with torch.no_grad():
            correct += float(((rec.logits.argmax(1) == label) & m).sum())
            count += float(m.sum())
    return total, (correct / max(count, 1.0))


def visible_at_levels(visible: torch.Tensor) -> list[torch.Tensor]:
    v = visible.float().unsqueeze(1)
    return [visible, F.avg_pool2d(v, 2)[:, 0] > 0.99, F.avg_pool2d(v, 4)[:, 0] > 0.99]


def batch_features(net: DelsNet, batch: dict, refiner: bool = True) -> tuple[ViewFeatures, ViewFeatures]:
    """The FPN features of a batch's references and sources, as training computes them (its
    BatchNorm layers see these passes: training.average measures their statistics the same way)."""
    B = batch["ref"].shape[0]
    if batch["src"].shape == batch["ref"].shape:  # one FPN pass for both
        return ViewFeatures.compute(net, torch.cat([batch["ref"], batch["src"]], 0), refiner).split(B)
    # a cropped reference, whole sources
    return ViewFeatures.compute(net, batch["ref"], refiner), ViewFeatures.compute(net, batch["src"], refiner)


def other_sources(net: DelsNet, batch: dict, levels) -> list[tuple[ViewFeatures, list]]:
    """The batch's other sources (make_batch's "others") as the multi-view correlation takes them:
    (their features, their lines per level), in one FPN pass (they are whole views of one size)."""
    B, _, H, W = batch["ref"].shape
    feats = ViewFeatures.compute(net, torch.cat([o["image"] for o in batch["others"]]), refiner=False)
    out = []
    for o in batch["others"]:
        f, feats = feats.split(B)
        out.append((f, level_lines(batch["K_ref"], o["K"], batch["T_ref"], o["T"], (H, W), batch["depth0"], levels)))
    return out


def train_step(net: DelsNet, batch: dict, opts: SearchOptions, levels, train_er: bool, train_c: bool,
               again: bool = False):
    """One optimisation step's losses (not yet backpropagated) and metrics. again=True: the second
    search's own ER-Nets and C-Net (DelsNet.search_nets) on the frozen FPN's features. A batch with
    other sources (make_batch's "others") is searched with the multi-view correlation, as the
    pipeline's multi-view candidates are (SearchOptions.multiview)."""
    B, _, H, W = batch["ref"].shape
    with torch.set_grad_enabled(train_er and not again):
        ref, src = batch_features(net, batch)
        others = other_sources(net, batch, levels) if batch.get("others") else None
    lines = level_lines(batch["K_ref"], batch["K_src"], batch["T_ref"], batch["T_src"], (H, W), batch["depth0"], levels)
    gt = level_depths(batch["depth"])
    vis = visible_at_levels(batch["visible"])
    with torch.set_grad_enabled(train_er):
        res, conf = estimate_depth(net, ref, src, lines, opts, levels=levels, record=train_er, again=again,
                                   others=others)
    out = {}
    loss = torch.zeros((), device=batch["ref"].device)
    if train_er:
        l_er, acc = er_loss(res.records, lines, gt, vis, opts.k)
        loss = loss + l_er
        out["er_loss"] = float(l_er.detach())
        out["acc"] = acc
    j = res.level
    L = lines[j]
    E_gt = L.depth_to_residual(gt[j].clamp_min(1e-12))
    m = (gt[j] > 0) & L.valid & torch.isfinite(E_gt)
    err = (res.E - E_gt).abs()
    if j == 0 and train_c:
        c_gt = (err < GAMMA).float()
        conf_t = net.search_nets(again)[1](res.entropy.detach().unsqueeze(1))[:, 0]
        l_c = (F.binary_cross_entropy(conf_t.clamp(1e-6, 1 - 1e-6), c_gt, reduction="none") * m).sum() / m.sum().clamp_min(1)
        loss = loss + l_c
        out["c_loss"] = float(l_c.detach())
    with torch.no_grad():
        mv = m & vis[j]
        out["epi<1px"] = float(((err < 2.0 ** -j) & mv).sum() / mv.sum().clamp_min(1))  # 1 px of level 0
        rel = (res.depth - gt[j]).abs() / gt[j].clamp_min(1e-12)
        out["rel<2%"] = float(((rel < 0.02) & mv).sum() / mv.sum().clamp_min(1))
    return loss, out


def refiner_step(net: DelsNet, batch: dict):
    """One step's refiner loss (not yet backpropagated) and metrics: the search and the features
    frozen (no gradient), the refiner trained on the search's own level-0 estimates. A batch with
    other sources is searched with the multi-view correlation, as the pipeline's multi-view
    candidates are, whose estimates the refiner then moves on the pair's features as it does there."""
    B, _, H, W = batch["ref"].shape
    opts = SearchOptions(refiner=False)  # the paper's inference iterations: the estimates it will refine
    with torch.no_grad():
        ref, src = batch_features(net, batch, refiner=False)
    # the refiner's own features, with their gradient (the FPN's stay frozen)
    ref.refine = net.refiner.features(batch["ref"], ref.pyr[0][0])
    src.refine = net.refiner.features(batch["src"], src.pyr[0][0])
    with torch.no_grad():
        lines = level_lines(batch["K_ref"], batch["K_src"], batch["T_ref"], batch["T_src"], (H, W),
                            batch["depth0"], LEVELS)
        others = other_sources(net, batch, LEVELS) if batch.get("others") else None
        res, _ = estimate_depth(net, ref, src, lines, opts, others=others)
        L = lines[0]
        gt = batch["depth"]
        E_gt = L.depth_to_residual(gt.clamp_min(1e-12))
        target = (E_gt - res.E).float()
        m = (gt > 0) & batch["visible"] & res.valid & ~res.last_outer & torch.isfinite(target)
    offset = refiner_offset(net, ref, src, L, res)
    loss = refiner_loss(offset, torch.nan_to_num(target), m)
    with torch.no_grad():
        near = m & (target.abs() < REACH)
        n = near.sum().clamp_min(1)
        out = {"r_loss": float(loss.detach()),
               "near": float(near.sum() / m.sum().clamp_min(1)),   # share of matches within the reach
               "epi<q_before": float(((target.abs() < SAMPLE_STEP) & near).sum() / n),
               "epi<q_after": float((((target - offset).abs() < SAMPLE_STEP) & near).sum() / n)}
    return loss, out


def er_parameter_names(net: DelsNet) -> list[str]:
    """The parameters opt_er optimises, in its order (everything but the C-Net, the refiner, the
    propagation net and the second search's own nets)."""
    return [n for n, _ in net.named_parameters()
            if not n.startswith(("cnet.", "refiner.", "propagation.", "propagation_next.", "ernets_again.", "cnet_again."))]


def _grown(net: DelsNet, part: str | tuple[str, ...], version: int, **cfg_changes) -> DelsNet:
    """The same network with a new part (its parameters named `part`..., or any of several) added by cfg_changes; every
    other tensor keeps its value. `version` is the first architecture version that knows the part, so
    older code refuses such a file with a clear message."""
    from dataclasses import replace
    grown = DelsNet(replace(net.cfg, version=max(net.cfg.version, version), **cfg_changes)).to(
        next(net.parameters()).device)
    missing, unexpected = grown.load_state_dict(net.state_dict(), strict=False)
    if unexpected or any(not k.startswith(part) for k in missing):
        raise ValueError(f"cannot grow: unexpected {unexpected[:3]}, missing {missing[:3]}")
    return grown


def grow_detail(net: DelsNet, width: int) -> DelsNet:
    """The same network with a level-0 detail branch of `width` added to the FPN (architecture
    v3). The branch's last convolution is zero, so the grown network computes what `net` did."""
    return _grown(net, "fpn.detail.", 3, fpn_detail_width=width)


def grow_refiner(net: DelsNet, width: int) -> DelsNet:
    """The same network with a sub-pixel refiner of `width` added (architecture v4); everything
    else keeps its weights. Until trained the refiner moves estimates by noise, so it is trained
    (`--refiner-only`) before such a file is used."""
    torch.manual_seed(0)
    return _grown(net, "refiner.", 4, refiner_width=width)


def grow_second_search(net: DelsNet) -> DelsNet:
    """The same network with ER-Nets and a C-Net of the second search's own (architecture v8), copies
    of the first search's, so the grown file computes what `net` did until they are trained
    (`--second-search-only`)."""
    grown = _grown(net, ("ernets_again.", "cnet_again."), 8, second_search_nets=True)
    grown.ernets_again.load_state_dict(net.ernets.state_dict())
    grown.cnet_again.load_state_dict(net.cnet.state_dict())
    return grown


def grow_propagation(net: DelsNet, width: int) -> DelsNet:
    """The same network with a propagation net of `width` added (architecture v5); everything else
    keeps its weights. Its gates start near 0, so the grown file's depths are nearly the old ones
    until `training.train_propagation` trains it."""
    torch.manual_seed(0)
    return _grown(net, "propagation.", 5, propagation_width=width)


def add_propagation_pass(net: DelsNet) -> DelsNet:
    """The same network with one more propagation pass (architecture v7): a net that runs on the
    last pass's depth map, starting as a copy of the last pass with its gates (and its choice's)
    shut, so the grown file's depths are nearly the old ones while its features are already trained."""
    if net.propagation is None:
        raise ValueError("the weights have no propagation net to add a pass to")
    n = net.cfg.propagation_passes
    grown = _grown(net, f"propagation_next.{n - 1}.", 7, propagation_passes=n + 1)
    new = grown.propagation_passes()[-1]
    new.load_state_dict(net.propagation_passes()[-1].state_dict())
    with torch.no_grad():
        for group in ("gates", "choice"):
            a, size = new.layout[group]
            if size:
                rows = slice(a, a + size) if group == "gates" else slice(a + size - 1, a + size)
                new.head.weight[rows] = 0
                new.head.bias[rows] = PropagationNet.GATE_INIT
    return grown


def extend_propagation(net: DelsNet, dilations: tuple[int, ...] | None = None, candidates: int | None = None,
                       planar: bool | None = None) -> DelsNet:
    """The same network with its propagation net extended (architecture v6): its steps to
    `dilations`, which must hold the old steps in their order, and/or a first choice among
    `candidates` of the sources' depths (once chosen, their number stays), and/or planar options in
    every step. The old steps keep their head rows, the new inputs start with zero weights, the new
    steps and choice with their gates near 0 and the planar options with a low weight, so the
    extended file's depths are nearly the old ones until trained. Every pass of a file of several
    (v7) is extended alike, since its passes share one configuration."""
    from dataclasses import replace
    old, c0, p0 = tuple(net.cfg.propagation_dilations), net.cfg.propagation_candidates, net.cfg.propagation_planar
    dilations = old if dilations is None else tuple(int(d) for d in dilations)
    c1 = c0 if candidates is None else int(candidates)
    p1 = p0 if planar is None else bool(planar)
    if c0 and c1 != c0:  # new logits would take a share of the trained choice's softmax
        raise ValueError(f"cannot change the propagation net's candidates from {c0} to {c1}")
    if p0 and not p1:
        raise ValueError("cannot remove the propagation net's planar options")
    _step_positions(old, dilations)  # refuse a sequence that does not hold the old one before building anything
    grown = DelsNet(replace(net.cfg, version=max(net.cfg.version, 6), propagation_dilations=dilations,
                            propagation_candidates=c1, propagation_planar=p1)).to(next(net.parameters()).device)
    prefixes = ["propagation."] + [f"propagation_next.{i}." for i in range(len(net.propagation_next))]
    sd = net.state_dict()
    old_t = [{k: sd.pop(pre + k) for k in GROWN_PARAMETERS} for pre in prefixes]
    missing, unexpected = grown.load_state_dict(sd, strict=False)
    if unexpected or sorted(missing) != sorted(pre + k for pre in prefixes for k in GROWN_PARAMETERS):
        raise ValueError(f"cannot grow: unexpected {unexpected[:3]}, missing {missing[:3]}")
    new = grown.state_dict()
    with torch.no_grad():  # the fresh head is zero with the gates' (planar logits') bias at GATE_INIT (PLANAR_INIT); the old rows move over
        for pre, was, before, after in zip(prefixes, old_t, net.propagation_passes(), grown.propagation_passes()):
            fresh = {k: new[pre + k] for k in GROWN_PARAMETERS}
            for key, t in carry_grown(before, after, was, fresh).items():
                new[pre + key].copy_(t)
    return grown


# the propagation net's parameters whose shape changes when it is extended (the rest are kept as they are)
GROWN_PARAMETERS = ("head.weight", "head.bias", "stem.0.0.weight")


def _step_positions(old: tuple[int, ...], new: tuple[int, ...]) -> list[int]:
    """The position in `new` of each of the `old` steps: the first match after the previous one."""
    where, j = [], 0
    for d in old:
        while j < len(new) and new[j] != d:
            j += 1
        if j == len(new):
            raise ValueError(f"cannot grow the propagation steps {old} into {new}: not in that order")
        where.append(j)
        j += 1
    return where


def carry_grown(old, grown, tensors: dict, fresh: dict | None = None) -> dict:
    """The GROWN_PARAMETERS-shaped `tensors` of propagation net `old` (its parameters, or Adam's moments
    of them) placed where `grown` (extended from it) keeps them: the old steps' head rows at their
    steps' new positions, the other groups in order, the stem's old input channels first. The rest of
    each comes from `fresh` (the grown net's own values; zeros where not given)."""
    where = _step_positions(old.dilations, grown.dilations)
    rows = []  # (old row, new row): per-step groups follow their step, the others keep their order
    for group, per_step in (("logits", 9), ("gates", 1), ("confidence", None), ("choice", None), ("planar", 8)):
        (a, size), (b, _) = old.layout[group], grown.layout[group]
        if per_step is None:
            rows += [(a + r, b + r) for r in range(size)]
        elif size:
            rows += [(a + per_step * i + r, b + per_step * k + r) for i, k in enumerate(where) for r in range(per_step)]
    src, dst = (torch.tensor(r) for r in zip(*rows))
    shapes = dict(grown.named_parameters())
    out = {}
    for key, t in tensors.items():
        o = fresh[key].clone() if fresh else torch.zeros_like(shapes[key])
        if key == "stem.0.0.weight":  # new candidates' input channels start at 0
            o.zero_()
            o[:, :t.shape[1]] = t
        else:
            o[dst] = t[src]
        out[key] = o
    return out


def remap_adam_state(saved: dict, old_names: list[str], new_names: list[str]) -> dict:
    """An Adam state_dict saved for parameters `old_names` re-keyed for `new_names` (by name):
    the kept parameters keep their moments, new ones start fresh."""
    index = {n: i for i, n in enumerate(new_names)}
    state = {index[old_names[i]]: st for i, st in saved["state"].items() if old_names[i] in index}
    groups = [dict(saved["param_groups"][0], params=list(range(len(new_names))))]
    return {"state": state, "param_groups": groups}


def load_or_init(fresh: bool, device, lr: float, weights: str = BUNDLED, state_path: str = STATE,
                 grow_detail_width: int = 0, grow_refiner_width: int = 0, grow_second: bool = False):
    """-> net, opt_er, opt_c, opt_r (None without a refiner), opt_a (the second search's own nets';
    None without them), state."""
    if not fresh and os.path.isfile(weights):
        net = load_weights(weights, device)
    else:
        torch.manual_seed(0)
        net = DelsNet(ModelConfig()).to(device)
    old_names = er_parameter_names(net)
    if grow_detail_width and net.cfg.fpn_detail_width == 0:
        net = grow_detail(net, grow_detail_width)
        print(f"grew a level-0 detail branch of width {grow_detail_width} (architecture v{net.cfg.version})")
    if grow_refiner_width and net.refiner is None:
        net = grow_refiner(net, grow_refiner_width)
        print(f"grew a sub-pixel refiner of width {grow_refiner_width} (architecture v{net.cfg.version})")
    if grow_second and net.ernets_again is None:
        net = grow_second_search(net)
        print(f"grew the second search's own ER-Nets and C-Net (architecture v{net.cfg.version})")
    er_names = set(er_parameter_names(net))
    opt_er = torch.optim.Adam([p for n, p in net.named_parameters() if n in er_names], lr=lr)
    opt_c = torch.optim.Adam(net.cnet.parameters(), lr=lr)
    opt_r = torch.optim.Adam(net.refiner.parameters(), lr=lr) if net.refiner is not None else None
    opt_a = (torch.optim.Adam([*net.ernets_again.parameters(), *net.cnet_again.parameters()], lr=lr)
             if net.ernets_again is not None else None)
    state = {"step": 0, "cnet_step": 0, "refiner_step": 0, "second_search_step": 0, "seconds": 0.0, "samples": 0,
             "next_seed": 0}
    if not fresh and os.path.isfile(state_path):
        st = torch.load(state_path, map_location=device, weights_only=True)
        new_names = er_parameter_names(net)
        saved_er = st["opt_er"] if new_names == old_names else remap_adam_state(st["opt_er"], old_names, new_names)
        try:
            opt_er.load_state_dict(saved_er)
            opt_c.load_state_dict(st["opt_c"])
        except (ValueError, KeyError) as e:  # the parameter set changed (architecture version)
            print(f"optimiser state not reused ({e}); Adam restarts, step counter kept")
        if opt_r is not None and "opt_r" in st:
            opt_r.load_state_dict(st["opt_r"])
        if opt_a is not None and "opt_a" in st:
            opt_a.load_state_dict(st["opt_a"])
        state.update({k: st[k] for k in state if k in st})
        for opt in (opt_er, opt_c, opt_r, opt_a):
            for g in (opt.param_groups if opt is not None else []):
                g["lr"] = lr
    return net, opt_er, opt_c, opt_r, opt_a, state


def save_all(net, opt_er, opt_c, state, info: dict, weights: str = BUNDLED, state_path: str = STATE, opt_r=None,
             opt_a=None):
    os.makedirs(os.path.dirname(os.path.abspath(state_path)), exist_ok=True)
    if os.path.isfile(weights):  # the propagation net's record (train_propagation) stays with its tensors
        info = {**{k: v for k, v in weights_info(weights).items() if k.startswith("propagation")}, **info}
    save_weights(net, weights, info)
    tmp = state_path + ".tmp"
    extra = {name: opt.state_dict() for name, opt in (("opt_r", opt_r), ("opt_a", opt_a)) if opt is not None}
    torch.save({"opt_er": opt_er.state_dict(), "opt_c": opt_c.state_dict(), **extra, **state}, tmp)
    os.replace(tmp, state_path)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=0, help="stop after this wall time (0 = use --steps)")
    ap.add_argument("--steps", type=int, default=0, help="steps to run in this call")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-4,
                    help="the rate of the shipped run since session 4 (MODEL.md lists each session's)")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--render-scales", default="1,1,2,4",
                    help="comma list: scenes are rendered at these multiples of width x height in turn and "
                         "the references cropped to width x height (sources stay whole)")
    ap.add_argument("--pose-noise", type=float, default=4.0, metavar="PX",
                    help="turn each source camera by up to PX pixels' worth (labels follow the true match "
                         "along the turned camera's line, pairs.match_depth): tolerance of calibration "
                         "error; 0 = exact cameras")
    ap.add_argument("--pool", type=int, default=64)
    ap.add_argument("--refresh-every", type=int, default=3,
                    help="steps between two refreshes of the pool (each brings --refresh-scenes new scenes)")
    ap.add_argument("--workers", type=int, default=0,
                    help="processes rendering scenes beside the steps (for a GPU run: a scene costs more than a "
                         "step there); refresh then swaps in up to --refresh-scenes finished scenes without waiting")
    ap.add_argument("--multiview", type=float, default=0.0, metavar="SHARE",
                    help="share of the steps searched with the multi-view correlation over the scene's other views "
                         "(SearchOptions.multiview; 0: the paper's pairs only); with --refiner-only the refiner "
                         "learns that search's estimates in that share of its steps")
    ap.add_argument("--refresh-scenes", type=int, default=1, help="new scenes per refresh")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--fresh", action="store_true", help="start from random weights")
    ap.add_argument("--cnet-only", action="store_true", help="freeze ER-Net, train C-Net alone")
    ap.add_argument("--refiner-only", action="store_true",
                    help="freeze the search's networks, train the sub-pixel refiner alone on the estimates of the "
                         "paper's inference iterations (2,2,4; --iterations does not apply)")
    ap.add_argument("--second-search-only", action="store_true",
                    help="freeze all else, train the second search's own ER-Nets and C-Net on per-pixel starts "
                         "(pairs.pixel_start); grown as copies of the first search's where the file has none")
    ap.add_argument("--grow-refiner", type=int, default=0, metavar="WIDTH",
                    help="add the sub-pixel refiner (architecture v4) to weights that lack it")
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--snapshot-every", type=int, default=0, metavar="N",
                    help="also keep the weights every N steps of this run, as SNAPSHOTS/stepS.safetensors, for "
                         "training.average (the mean of a run's snapshots, MODEL.md 'Session 14')")
    ap.add_argument("--snapshots", default=SNAPSHOTS, help="folder for --snapshot-every (not committed)")
    ap.add_argument("--weights", default=BUNDLED, help="weights file to resume from and save to")
    ap.add_argument("--state", default=STATE, help="optimiser state file beside the weights")
    ap.add_argument("--log", default=LOG)
    ap.add_argument("--iterations", default="3,2,4", type=parse_iterations,
                    help="search iterations I0,I1,I2 (full, half, quarter) or a preset; e.g. 3,2,4 trains level 0 "
                         "at the paper's ε0 = 0.5 px, which the paper's 2,2,4 never reaches (δ carries over)")
    ap.add_argument("--grow-detail", type=int, default=0, metavar="WIDTH",
                    help="add the level-0 detail branch (architecture v3) to weights that lack it")
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    if args.threads:
        torch.set_num_threads(args.threads)
    net, opt_er, opt_c, opt_r, opt_a, state = load_or_init(args.fresh, device, args.lr, args.weights, args.state,
                                                           args.grow_detail, args.grow_refiner, args.second_search_only)
    if args.refiner_only and opt_r is None:
        print("--refiner-only needs weights with a refiner: add one with --grow-refiner WIDTH", file=sys.stderr)
        return 2
    # --cnet-only / --refiner-only: the ER-Net frozen means its BatchNorm statistics too (train mode
    # would move the FPN's running statistics, so the shipped features would change)
    second = args.second_search_only
    frozen_er = args.cnet_only or args.refiner_only or second
    net.train(not frozen_er)
    net.cnet.train(not (args.refiner_only or second))
    if net.refiner is not None:
        net.refiner.train(args.refiner_only)
    if second:
        net.ernets_again.train()
        net.cnet_again.train()
    opts = SearchOptions(iterations=args.iterations)
    rng = np.random.default_rng(state["step"] * 7919 + 17)
    scales = tuple(int(x) for x in args.render_scales.split(","))
    pool = ScenePool(args.pool, seed0=state["next_seed"], width=args.width, height=args.height, views=args.views,
                     render_scales=scales, pose_noise_px=args.pose_noise, workers=args.workers,
                     per_pixel_start=second)
    os.makedirs(os.path.dirname(os.path.abspath(args.log)), exist_ok=True)
    t_start = time.time()
    done = 0
    hist: list[dict] = []
    with _StopRequest() as stop:
        while True:
            if stop.requested:
                print(f"stopping on {stop.requested} after step {state['step']}", flush=True)
                break
            if args.minutes and time.time() - t_start > args.minutes * 60:
                break
            if args.steps and done >= args.steps:
                break
            if not args.minutes and not args.steps:
                break
            t0 = time.time()
            step = state["step"]
            levels = stage_levels(step) if not frozen_er else LEVELS
            train_er = not frozen_er
            train_c = levels[-1] == 0 and not (args.refiner_only or second)
            # a share of the batches with the scene's other views: the multi-view correlation
            # (a refiner-only run: the estimates of the multi-view search, which the refiner also moves in the pipeline)
            mv = bool(args.multiview > 0 and (not frozen_er or args.refiner_only) and rng.uniform() < args.multiview)
            batch = make_batch(pool.pairs(args.batch, rng, other_sources=args.views if mv else 0), device)
            if args.refiner_only:
                loss, m = refiner_step(net, batch)
            elif second:
                loss, m = train_step(net, batch, opts, LEVELS, True, True, again=True)
            else:
                loss, m = train_step(net, batch, opts, levels, train_er, train_c)
            if mv:   # logged apart: a multi-view step's figures are not a pair's
                m = {k + ("_mv" if k in STEP_FIGURES else ""): v for k, v in m.items()}
            opt_er.zero_grad(set_to_none=True)
            opt_c.zero_grad(set_to_none=True)
            for opt in (opt_r, opt_a):
                if opt is not None:
                    opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
                if train_er:
                    opt_er.step()
                if train_c:
                    opt_c.step()
                if args.refiner_only:
                    opt_r.step()
                if second:
                    opt_a.step()
            if done % args.refresh_every == 0:
                pool.refresh(args.refresh_scenes, rng)
            state["next_seed"] = pool.next_seed
            if train_er:
                state["step"] += 1
            if train_c:
                state["cnet_step"] += 1
            if args.refiner_only:
                state["refiner_step"] += 1
            if second:
                state["second_search_step"] += 1
            state["samples"] += args.batch
            dt = time.time() - t0
            state["seconds"] += dt
            done += 1
            m.update(step=state["step"], cnet_step=state["cnet_step"], refiner_step=state["refiner_step"],
                     second_search_step=state["second_search_step"], levels=list(levels), sec=round(dt, 2))
            hist.append(m)
            if done % 10 == 0:
                keys = ["er_loss", "c_loss", *STEP_FIGURES, *(k + "_mv" for k in STEP_FIGURES)]
                avg = {k: round(float(np.mean([h[k] for h in hist[-10:] if k in h])), 4) for k in keys
                       if any(k in h for h in hist[-10:])}
                line = dict(step=state["step"], cnet_step=state["cnet_step"], refiner_step=state["refiner_step"],
                            second_search_step=state["second_search_step"], levels=list(levels),
                            sec_per_step=round(float(np.mean([h["sec"] for h in hist[-10:]])), 2),
                            hours=round(state["seconds"] / 3600, 3), **avg)
                print(json.dumps(line), flush=True)
                with open(args.log, "a") as f:
                    f.write(json.dumps(line) + "\n")
            if done % args.save_every == 0:
                save_all(net, opt_er, opt_c, state, _info(state, device), args.weights, args.state, opt_r, opt_a)
            if args.snapshot_every and done % args.snapshot_every == 0:
                os.makedirs(args.snapshots, exist_ok=True)
                # a refiner-only run keeps the ER-Net's step: its snapshots are told apart by the refiner's
                name = (f"step{state['step']}" + (f"_refiner{state['refiner_step']}" if args.refiner_only else "")
                        + (f"_second{state['second_search_step']}" if second else ""))
                snapshot = os.path.join(args.snapshots, name + ".safetensors")
                save_weights(net, snapshot, _info(state, device))
    pool.close()
    save_all(net, opt_er, opt_c, state, _info(state, device), args.weights, args.state, opt_r, opt_a)
    print(f"saved step {state['step']} ({state['seconds'] / 3600:.2f} h of training in all)")


class _StopRequest:
    """SIGINT / SIGTERM while training: finish the current step, save, exit (a second SIGINT
    interrupts at once). Stopping a run by hand then loses no steps and leaves weights and
    optimiser state of the same step."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = ""
        self._previous = {}
        try:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: signals cannot be caught here
            self.restore()

    def _handle(self, signum, _frame):
        self.requested = signal.Signals(signum).name
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def __enter__(self):
        return self

    def __exit__(self, *_exc):
        self.restore()

    def restore(self):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def _info(state: dict, device) -> dict:
    return {"er_steps": state["step"], "cnet_steps": state["cnet_step"], "refiner_steps": state["refiner_step"],
            "second_search_steps": state["second_search_step"], "samples": state["samples"],
            "train_hours": round(state["seconds"] / 3600, 3), "device_last": str(device),
            "data": "training.synth (procedural scenes)"}


if __name__ == "__main__":
    sys.exit(main())
