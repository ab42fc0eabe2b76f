"""Average weight files saved along one training run (stochastic weight averaging).

At a constant learning rate the weights wander around the plateau that training has reached, and
the step where a session happens to stop decides ±2-3 points on the validation split (MODEL.md,
"Session 13"). The mean of checkpoints taken along the run lies nearer the middle of that plateau
(Izmailov et al. 2018, "Averaging weights leads to wider optima and better generalization").

Floating-point tensors are averaged; integer buffers (BatchNorm's batch counters) are taken from
the latest file. The files must share one architecture. The BatchNorm running statistics are either
the mean of the files' (the default) or, with --bn-batches N, measured afresh for the mean network
on N training batches: a file's statistics are a momentum-0.1 average of its last ~10 batches, so
they are noisy themselves, and the mean network's activations are not the mean of the files'.

    python -m training.average --out averaged.safetensors a.safetensors b.safetensors ...
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from dels_blender.core.errors import DelsError
from dels_blender.core.models import DelsNet
from dels_blender.core.weights_io import load_weights, save_weights, weights_info

from .pairs import make_batch
from .synth import VALIDATION_SEED_START
from .train import ScenePool, batch_features

# scenes for measuring BatchNorm statistics: training scenes (never the validation split) from
# the top of the training seeds, far from the ~10^4 seeds that training runs have drawn
BN_SEED_START = VALIDATION_SEED_START - 100_000


def average_weights(paths: list[str]) -> tuple[DelsNet, dict]:
    """The mean network of the files and its info: the latest file's, plus the steps averaged."""
    if not paths:
        raise DelsError("no weights files to average")
    infos = {p: weights_info(p) for p in paths}
    # the latest last, whatever order a shell glob gave (step10000 sorts before step9000)
    paths = sorted(paths, key=lambda p: infos[p].get("er_steps") or 0)
    last = load_weights(paths[-1])
    total = {k: v.double() for k, v in last.state_dict().items() if v.is_floating_point()}
    for p in paths[:-1]:
        net = load_weights(p)
        if net.cfg != last.cfg:
            raise DelsError(f"{p} has another architecture than {paths[-1]}; only files of one run can be averaged")
        for k, v in net.state_dict().items():
            if k in total:
                total[k] += v.double()
    state = last.state_dict()
    for k, v in total.items():
        state[k] = (v / len(paths)).to(state[k].dtype)
    last.load_state_dict(state)
    info = dict(infos[paths[-1]])
    info["averaged_er_steps"] = [infos[p].get("er_steps") for p in paths]
    return last, info


def recompute_batchnorm(net: DelsNet, batches: int, *, batch: int = 4, width: int = 160, height: int = 128,
                        views: int = 4, render_scales: tuple[int, ...] = (1, 1, 2, 4), pool: int = 16,
                        seed0: int = BN_SEED_START) -> None:
    """Replace the BatchNorm running statistics by their exact average over `batches` batches made
    as training makes them (the same crops, render scales and FPN passes), weights unchanged."""
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in bns]
    net.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over all batches seen
        m.train()
    scenes = ScenePool(pool, seed0=seed0, width=width, height=height, views=views, render_scales=render_scales)
    rng = np.random.default_rng(seed0)
    try:
        with torch.no_grad():
            for i in range(batches):
                # the BatchNorm layers are the FPN's: the refiner's features are not needed
                batch_features(net, make_batch(scenes.pairs(batch, rng), "cpu"), refiner=False)
                if i % 2 == 1:
                    scenes.refresh(1, rng)
    finally:
        scenes.close()
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        net.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="weights file to write")
    ap.add_argument("--bn-batches", type=int, default=0, metavar="N",
                    help="measure the BatchNorm statistics on N training batches (0: the files' mean)")
    ap.add_argument("weights", nargs="+", help="weights files of one run (taken in the order of their steps)")
    args = ap.parse_args(argv)
    try:
        net, info = average_weights(args.weights)
    except DelsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.bn_batches > 0:
        recompute_batchnorm(net, args.bn_batches)
        info["bn_batches"] = args.bn_batches
    save_weights(net, args.out, info)
    print(f"wrote {args.out}: mean of {len(args.weights)} files, ER-Net steps {info['averaged_er_steps']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
