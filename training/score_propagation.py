"""Score a weights file's propagation passes, and the plane fill and smoothing after them, on cached fusions: the share
of ground-truth pixels within 1 / 2 / 5 % before and after, per file and averaged, the way
training.evaluate counts it (missing depths are failures).

    python -m training.fusion_cache --out VAL --split validation --count 8
    python -m training.score_propagation --weights W --data 'VAL/val_*.npz'       # = evaluate --val 8 (*)
    python -m training.score_propagation --weights W --data 'DATA/fusion_*0.npz'  # train_propagation's held-out files

Minutes instead of the half hour of `training.evaluate --val 8`, since the search and fusion are cached:
what lets a session compare propagation nets on the split itself. (*) Exactly without the plane fill
(--no-plane-fill --no-smoothing); with them within about 0.1, since the cache holds the confidences in float16 and the
fill's RANSAC then draws some other samples (session 24: 54.41 against 54.5 within 2 %).
"""
from __future__ import annotations

import argparse
import glob
import json
import sys

import numpy as np
import torch

from dels_blender.core.config import FusionOptions
from dels_blender.core.models.propagation import propagate
from dels_blender.core.pipeline import finish_view
from dels_blender.core.weights_io import BUNDLED, load_weights

from .evaluate import depth_metrics
from .train_propagation import as_batch, load_fusion

KEYS = ("ca<1%", "ca<2%", "ca<5%")


def score_file(net, path: str, device="cpu", passes=None, beta: float = FusionOptions.beta,
               plane_fill: bool = FusionOptions.plane_fill, smooth: bool = FusionOptions.smooth,
               weak_fill: bool = FusionOptions.weak_fill, edge_select: bool = FusionOptions.edge_select) -> dict:
    """Before / after scores of one fusion; `passes` (default: all of the file's) how many passes run,
    then the plane fill, the plane smoothing, the weak-surface fill and the depth-edge selection (unless plane_fill / smooth /
    weak_fill / edge_select is False), as the pipeline's last round; depths whose confidence is below beta are dropped,
    as the pipeline's β filter does (the fused C-Net confidence, or the plane's where it filled)."""
    s = load_fusion(path)
    b = as_batch([s], device)
    nets = net.propagation_passes()[:passes]
    with torch.no_grad():
        depth, _ = propagate(nets, b["image"], b["depth"], b["confidence"], b["cand_depth"], b["cand_valid"],
                             b["cand_confidence"])
    conf = s["confidence"].astype(np.float32)
    before = depth_metrics(np.where(conf >= beta, s["depth"], 0), s["gt"])
    depth, conf = finish_view(s["image"], depth[0], torch.from_numpy(conf), torch.from_numpy(s["cand_depth"]),
                              torch.from_numpy(s["cand_confidence"].astype(np.float32)),
                              FusionOptions(plane_fill=plane_fill, smooth=smooth, weak_fill=weak_fill,
                                            edge_select=edge_select))
    depth, conf = depth.cpu().numpy(), conf.cpu().numpy()
    after = depth_metrics(np.where(conf >= beta, depth, 0), s["gt"])
    return {"seed": s["seed"], **{f"before_{k}": round(100 * before[k], 2) for k in KEYS},
            **{k: round(100 * after[k], 2) for k in KEYS}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=BUNDLED)
    ap.add_argument("--data", required=True, help="glob of training.fusion_cache files")
    ap.add_argument("--passes", type=int, default=None, help="run only the first N passes")
    ap.add_argument("--beta", type=float, default=FusionOptions.beta, help="the β filter (0: none)")
    ap.add_argument("--no-plane-fill", action="store_true", help="score the propagation alone, without the plane fill")
    ap.add_argument("--no-smoothing", action="store_true", help="without the plane smoothing after the fill")
    ap.add_argument("--no-weak-fill", action="store_true", help="without the weak-surface fill after the smoothing")
    ap.add_argument("--no-edge-select", action="store_true", help="without the depth-edge selection after the weak fill")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    paths = sorted(glob.glob(args.data))
    if not paths:
        sys.exit(f"error: no fusion files match {args.data}")
    net = load_weights(args.weights, args.device).eval()
    rows = [score_file(net, p, args.device, args.passes, args.beta, not args.no_plane_fill,
                       not args.no_smoothing, not args.no_weak_fill, not args.no_edge_select) for p in paths]
    for r in rows:
        print(json.dumps(r))
    mean = {k: round(float(np.mean([r[k] for r in rows])), 2) for k in rows[0] if k != "seed"}
    print(json.dumps({"files": len(rows), **mean}))


if __name__ == "__main__":
    main()
