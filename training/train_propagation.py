"""Train the propagation net (architecture v5; passes since v7) on cached fusions; resumable from the committed checkpoint.

    python -m training.fusion_cache --out DATA --count 200                 # the data (not committed)
    python -m training.train_propagation --data DATA --minutes 30          # continue training
    python -m training.train_propagation --data DATA --grow 16 --minutes 30  # add the net to a v4 file
    python -m training.train_propagation --data DATA --passes 2 --minutes 30 # add a second pass (v7), train it alone

Everything else in the weights file stays frozen: the net learns on what the shipped search and
fusion produce; of a file with several passes only the last trains, on what the earlier ones make.
Per step a batch of random crops (random horizontal flips) of the cached 640x480 fusions; the loss
is propagation.propagation_loss. Every file whose seed ends in 0 is held out and scored whole every
--eval-every steps (share of ground-truth pixels within 2 % before and after).
Ctrl-C or SIGTERM saves weights and optimiser state of the last step and exits. The optimiser state
and step counter go to training/checkpoint/propagation_state.pt (the ER-Net's train_state.pt is
left alone).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np
import torch

from dels_blender.core.models.propagation import propagate, propagation_loss
from dels_blender.core.weights_io import BUNDLED, load_weights, save_weights, weights_info

from .train import GROWN_PARAMETERS, _StopRequest, add_propagation_pass, carry_grown, extend_propagation, grow_propagation

HERE = os.path.dirname(os.path.abspath(__file__))
STATE = os.path.join(HERE, "checkpoint", "propagation_state.pt")
LOG = os.path.join(HERE, "logs", "propagation.jsonl")


# what the net reads of a cached fusion, and its ground truth (the cache holds more, for diagnosis)
FIELDS = ("image", "depth", "confidence", "cand_depth", "cand_confidence", "gt")


def load_fusion(path: str) -> dict:
    """One cached fusion: what the net reads, its ground truth and the scene's seed."""
    z = np.load(path)
    return {k: z[k] for k in FIELDS} | {"seed": int(z["seed"])}


def carried_adam_state(saved: dict, old, prop) -> dict:
    """Adam's state_dict `saved` for propagation net `old` made fit for `prop`, the same net or
    extended from it: the moments of the extended parameters' old rows (channels) move where
    carry_grown puts those; their new rows start with no momentum and with the median second moment
    of their tensor, so that the first steps of a new part are of the size of its trained
    neighbours' (zero would make them up to ten times the learning rate, since the step count, and
    so Adam's bias correction, is shared by the whole tensor). Moments of any other shape are dropped."""
    names = [n for n, _ in prop.named_parameters()]
    shapes = {n: p.shape for n, p in prop.named_parameters()}
    old_shapes = {n: p.shape for n, p in old.named_parameters()}
    state = {}
    for i, st in saved["state"].items():
        if i >= len(names):
            continue
        n = names[i]
        if st["exp_avg"].shape == shapes[n]:
            state[i] = st
        elif n in GROWN_PARAMETERS and st["exp_avg"].shape == old_shapes[n] and old is not prop:
            sq = st["exp_avg_sq"]
            avg = carry_grown(old, prop, {n: st["exp_avg"]})[n]
            fresh = {n: torch.full(shapes[n], float(sq.median()), dtype=sq.dtype, device=sq.device)}
            state[i] = {**st, "exp_avg": avg, "exp_avg_sq": carry_grown(old, prop, {n: sq}, fresh)[n]}
    return {**saved, "state": state}


def as_batch(samples: list[dict], device) -> dict:
    """numpy fusions of the same size -> the tensors propagation_loss takes, by its argument names. The
    candidates are padded with empty maps to the batch's largest count: a scene where the selection skipped
    a source has fewer, and the multi-view search gives each source two (fusion_cache)."""
    n = max(s["cand_depth"].shape[0] for s in samples)
    pad = lambda a: np.concatenate([a, np.zeros((n - len(a), *a.shape[1:]), a.dtype)])  # noqa: E731
    t = lambda k, dt=torch.float32: torch.as_tensor(np.stack([s[k] for s in samples])).to(device, dt)  # noqa: E731
    tc = lambda k: torch.as_tensor(np.stack([pad(s[k]) for s in samples])).to(device, torch.float32)  # noqa: E731
    depth = t("depth")
    cand = tc("cand_depth")
    return dict(image=t("image").permute(0, 3, 1, 2) / 255.0, depth=depth, confidence=t("confidence"),
                cand_depth=cand, cand_valid=cand > 0, cand_confidence=tc("cand_confidence"), gt=t("gt"))


def random_crop(s: dict, h: int, w: int, rng) -> dict:
    H, W = s["depth"].shape
    y, x = rng.integers(0, H - h + 1), rng.integers(0, W - w + 1)
    flip = rng.random() < 0.5
    out = {}
    for k in FIELDS:
        a = s[k][..., y:y + h, x:x + w] if k != "image" else s[k][y:y + h, x:x + w]
        if flip:
            a = a[..., ::-1] if k != "image" else a[:, ::-1]
        out[k] = np.ascontiguousarray(a)
    return out


def through_earlier_passes(net, batch: dict) -> dict:
    """The batch with its fused depth replaced by what the passes before the last one make of it
    (unchanged with one pass): the last pass, the one trained, learns on its real input."""
    earlier = net.propagation_passes()[:-1]
    if not earlier:
        return batch
    with torch.no_grad():
        depth, _ = propagate(earlier, batch["image"], batch["depth"], batch["confidence"], batch["cand_depth"],
                             batch["cand_valid"], batch["cand_confidence"])
    return {**batch, "depth": depth}


def held_out_scores(net, samples: list[dict], device) -> dict:
    """Whole-map share within 2 % before / after the last pass and its loss, averaged over the held-out fusions."""
    rows = []
    with torch.no_grad():
        for s in samples:
            rows.append(propagation_loss(net.propagation_passes()[-1], **through_earlier_passes(net, as_batch([s], device)))[1])
    return {f"val_{k}": round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]} if rows else {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="folder of training.fusion_cache files")
    ap.add_argument("--weights", default=BUNDLED)
    ap.add_argument("--state", default=STATE)
    ap.add_argument("--log", default=LOG)
    ap.add_argument("--grow", type=int, default=0, metavar="WIDTH", help="add a propagation net of this width")
    ap.add_argument("--dilations", default="", metavar="D,D,...",
                    help="extend the net's propagation steps to these dilations (the old ones kept in order)")
    ap.add_argument("--candidates", type=int, default=None,
                    help="let the net first choose among this many of the sources' depths")
    ap.add_argument("--planar", action="store_true", help="add planar options (each direction's slope) to its steps")
    ap.add_argument("--passes", type=int, default=0,
                    help="add propagation passes up to this many (each a copy of the last with its gates shut); only the last is trained")
    ap.add_argument("--minutes", type=float, default=0)
    ap.add_argument("--steps", type=int, default=0)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", default="256x320", help="HxW")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--eval-every", type=int, default=200)
    ap.add_argument("--rescan-every", type=int, default=0, help="load new files of --data every N steps (0: never)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    net = load_weights(args.weights, device)
    if net.propagation is None:
        if not args.grow:
            print("the weights have no propagation net: add one with --grow WIDTH", file=sys.stderr)
            return 2
        net = grow_propagation(net, args.grow)
        print(f"grew a propagation net of width {args.grow} (architecture v{net.cfg.version})")
    dil = tuple(int(d) for d in args.dilations.split(",")) if args.dilations else net.cfg.propagation_dilations
    # the pass the state's Adam moments were saved for: the last one, as it was before any extension
    old_propagation = net.propagation_passes()[-1]
    cands = net.cfg.propagation_candidates if args.candidates is None else args.candidates
    planar = net.cfg.propagation_planar or args.planar
    if (dil != tuple(net.cfg.propagation_dilations) or cands != net.cfg.propagation_candidates
            or planar != net.cfg.propagation_planar):
        net = extend_propagation(net, dil, cands, planar)
        print(f"extended the propagation net: steps {dil}, {cands} candidates, planar options {planar} "
              f"(architecture v{net.cfg.version})")
    while net.cfg.propagation_passes < args.passes:
        net = add_propagation_pass(net)
        print(f"added propagation pass {net.cfg.propagation_passes} (architecture v{net.cfg.version})")
    net.eval()
    trained = net.propagation_passes()[-1]
    trained.train()
    opt = torch.optim.Adam(trained.parameters(), lr=args.lr)
    state = {"propagation_step": 0, "propagation_seconds": 0.0}
    if os.path.isfile(args.state):
        st = torch.load(args.state, map_location=device, weights_only=True)
        opt.load_state_dict(carried_adam_state(st["opt_p"], old_propagation, trained))
        state.update({k: st[k] for k in state if k in st})
        for g in opt.param_groups:
            g["lr"] = args.lr
    loaded: dict[str, dict] = {}
    train, held = [], []

    def rescan():
        """Load the fusions not yet loaded (fusion_cache may still be writing more beside the run)."""
        for f in sorted(glob.glob(os.path.join(args.data, "fusion_*.npz"))):
            if f not in loaded:
                loaded[f] = s = load_fusion(f)
                (held if s["seed"] % 10 == 0 else train).append(s)

    rescan()
    if not train:
        print(f"no training fusions in {args.data}", file=sys.stderr)
        return 2
    print(f"{len(train)} training and {len(held)} held-out fusions", flush=True)
    h, w = (int(x) for x in args.crop.split("x"))
    rng = np.random.default_rng(state["propagation_step"] * 7919 + 3)
    info = weights_info(args.weights)

    def save():
        os.makedirs(os.path.dirname(os.path.abspath(args.state)), exist_ok=True)
        info.update(propagation_steps=state["propagation_step"],
                    propagation_hours=round(state["propagation_seconds"] / 3600, 3),
                    propagation_data=f"training.fusion_cache ({len(train)} training scenes at the last save)")
        save_weights(net, args.weights, info)
        tmp = args.state + ".tmp"
        torch.save({"opt_p": opt.state_dict(), **state}, tmp)
        os.replace(tmp, args.state)

    os.makedirs(os.path.dirname(os.path.abspath(args.log)), exist_ok=True)
    t_start, done, hist = time.time(), 0, []
    with _StopRequest() as stop:
        while not stop.requested:
            if (args.minutes and time.time() - t_start > args.minutes * 60) or (args.steps and done >= args.steps) \
                    or not (args.minutes or args.steps):
                break
            t0 = time.time()
            b = as_batch([random_crop(train[i], h, w, rng) for i in rng.integers(0, len(train), args.batch)], device)
            loss, st = propagation_loss(trained, **through_earlier_passes(net, b))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trained.parameters(), 5.0)
            opt.step()
            state["propagation_step"] += 1
            state["propagation_seconds"] += time.time() - t0
            done += 1
            hist.append(st)
            if done % 20 == 0:
                line = {"step": state["propagation_step"], "hours": round(state["propagation_seconds"] / 3600, 3),
                        **{k: round(float(np.mean([x[k] for x in hist[-20:]])), 4) for k in st}}
                if done % args.eval_every == 0:
                    trained.eval()
                    line.update(held_out_scores(net, held, device))
                    trained.train()
                print(json.dumps(line), flush=True)
                with open(args.log, "a") as f:
                    f.write(json.dumps(line) + "\n")
            if args.rescan_every and done % args.rescan_every == 0:
                n = len(loaded)
                rescan()
                if len(loaded) > n:
                    print(f"{len(train)} training and {len(held)} held-out fusions", flush=True)
            if done % args.save_every == 0:
                save()
    save()
    print(f"saved propagation step {state['propagation_step']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
