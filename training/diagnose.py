"""Where the search loses pixels: the network's decisions level by level against a perfect classifier.

    python -m training.diagnose --val 4 --size 640x480 --sources 2
    python -m training.diagnose --scene ../shared/data/sun3d_room --refs 5 --sources 2   # a folder with ground truth
    python -m training.diagnose --val 3 --camera-error 0,2,4,6    # tolerance of camera error

Per source of each validation scene (before fusion), the share of pixels within 2 % relative depth
error when the network decides at every level, when an oracle (the true partition) decides at one
level or at the fine levels 1 and 0, and when the oracle decides everywhere (what the search, its
iteration budget and the initial depth allow at all). Also per level and iteration: the network's
accuracy on the pixels whose true partition is an inner one, exactly and within one partition.
With --camera-error: instead, the network's share within 2 % per source when the source camera it
is given is turned (random axis, seeded) so that its image moves by each of the given pixel counts;
real photographs' poses are off by some pixels (sun3d's by about 6).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

# which levels the oracle decides in each run
RUNS = {"network": (), "oracle@2": (2,), "oracle@1": (1,), "oracle@0": (0,), "oracle@1+0": (1, 0),
        "oracle": (2, 1, 0)}


def share_within_2pct(depth: np.ndarray, gt: np.ndarray) -> float:
    """evaluate's ca<2 % (a missing estimate fails); NaN without ground truth, so means skip it."""
    from training.evaluate import depth_metrics
    return depth_metrics(depth, gt)["ca<2%"] if (gt > 0).any() else float("nan")


def level_truths(depth: np.ndarray):
    """Ground-truth depth at levels 0, 1, 2 as [1, H, W] float64 tensors: the same as training's
    (`pairs.level_depths`: a coarse pixel is unknown, 0, across depth edges)."""
    import torch
    from training.pairs import level_depths
    return level_depths(torch.tensor(depth, dtype=torch.float64)[None])


def diagnose_pair(net, ref_feats, src_feats, lines, gt: np.ndarray, opts) -> dict:
    """ca<2 % of each run in RUNS, and per (level, iteration) [active, inner, inner correct, within ±1].
    Every run's estimate goes through the weights' sub-pixel refiner as the pipeline's does (unless
    opts.refiner is off or the file has none), so the network run is what the pipeline reports."""
    import torch
    from dels_blender.core.estimate import network_classifier, refine
    from dels_blender.core.search import dels_search, oracle_classifier, partition_labels
    gts = level_truths(gt)
    oracle = oracle_classifier(gts, opts.k)
    network = network_classifier(net, ref_feats, src_feats)
    out = {"ca2": {}, "levels": {}}
    for name, oracle_levels in RUNS.items():
        def classify(level, L, E, delta, ol=oracle_levels):
            return oracle(level, L, E, delta) if level in ol else network(level, L, E, delta)
        res = dels_search(classify, lines, opts, record=(name == "network"))
        if opts.refiner and net.refiner is not None:
            res = refine(net, ref_feats, src_feats, lines[0], res)
        out["ca2"][name] = share_within_2pct(res.depth[0].double().numpy(), gt)
        if name != "network":
            continue
        it: dict[int, int] = {}
        for r in res.records:
            i = it.get(r.level, 0)
            it[r.level] = i + 1
            L, dj = lines[r.level], gts[r.level].to(r.E_prev.dtype)
            E_gt = L.depth_to_residual(dj.clamp_min(1e-12))
            m = (dj > 0) & L.valid & torch.isfinite(E_gt) & r.active
            lab = partition_labels(E_gt - r.E_prev, r.delta, opts.k)
            pred = r.logits.argmax(1)
            inner = m & (lab >= 1) & (lab <= opts.k - 2)
            out["levels"][f"{r.level}.{i}"] = [float(m.sum()), float(inner.sum()), float(((pred == lab) & inner).sum()),
                                               float((((pred - lab).abs() <= 1) & inner).sum())]
    return out


def _pairs(net, scenes, num_sources: int, max_size: int, refiner: bool = True):
    """(reference features, source features, prepared ref, prepared source, initial depth, gt) per
    pair, views processed as the pipeline does (`prepare_view`) and the ground truth taken to size;
    refiner=False leaves out the refiner's features (a --no-refiner run)."""
    from dels_blender.core.estimate import ViewFeatures
    from dels_blender.core.initial_depth import initial_depth
    from dels_blender.core.io.images import prepare_view
    from dels_blender.core.pipeline import image_tensor
    from dels_blender.core.view_selection import select_sources
    from training.evaluate import gt_at
    for scene, gts in scenes:
        for ref_name, gt in gts.items():
            d0 = initial_depth(scene.view(ref_name), scene)
            ref = prepare_view(scene.view(ref_name), max_size)
            gt = gt_at(gt, (ref.height, ref.width))
            fr = ViewFeatures.compute(net, image_tensor(ref, "cpu"), refiner)
            for s in select_sources(scene, ref_name, num_sources):
                src = prepare_view(scene.view(s), max_size)
                yield fr, ViewFeatures.compute(net, image_tensor(src, "cpu"), refiner), ref, src, d0, gt


def _lines(ref, src, d0, cam_from_world_src=None):
    import torch
    from dels_blender.core.estimate import level_lines
    T = src.cam_from_world if cam_from_world_src is None else cam_from_world_src
    return level_lines(torch.tensor(ref.K)[None], torch.tensor(src.K)[None], torch.tensor(ref.cam_from_world)[None],
                       torch.tensor(T)[None], (ref.height, ref.width), torch.tensor([d0], dtype=torch.float64))


def camera_error_curve(net, scenes, num_sources: int, pixels, opts, max_size: int = 0, seed: int = 0) -> dict:
    """Per-source share within 2 % when the source camera handed to the search is turned by each
    of `pixels` (`pairs.turn_camera`, one random axis per pair and error): against the true depth,
    and against `pairs.match_depth` (where the true match lies along the turned camera's line: what
    a perfect matcher reports, so the second figure is the network's own tolerance)."""
    import torch
    from dels_blender.core.estimate import estimate_depth
    from training.pairs import match_depth, turn_camera
    rng = np.random.default_rng(seed)
    ca2 = {float(p): [] for p in pixels}
    ca2_match = {float(p): [] for p in pixels}

    with torch.no_grad():
        for fr, fs, ref, src, d0, gt in _pairs(net, scenes, num_sources, max_size, opts.refiner):
            for px in ca2:
                T = turn_camera(src.cam_from_world, src.K, rng.normal(size=3), px) if px else src.cam_from_world
                res, _ = estimate_depth(net, fr, fs, _lines(ref, src, d0, T), opts)
                d = res.depth[0].double().numpy()
                ca2[px].append(share_within_2pct(d, gt))
                ca2_match[px].append(share_within_2pct(d, match_depth(gt, ref.K, ref.cam_from_world, src.K,
                                                                      src.cam_from_world, T)))

    def table(c):
        return {f"{k:g}": round(float(np.nanmean(v)), 4) for k, v in c.items()}
    return {"ca<2% per source at camera error (px)": table(ca2),
            "ca<2% of the match per source at camera error (px)": table(ca2_match),
            "pairs": len(next(iter(ca2.values())))}


def diagnose(net, scenes, num_sources: int, opts, max_size: int = 0) -> dict:
    """scenes: (Scene, {reference name: depth}) as `evaluate.validation_scenes` or
    `evaluate.load_folder` give them; views are processed as the pipeline does (`prepare_view`,
    longest side max_size, 0 = as they are) and the ground truth taken to that size."""
    import torch
    ca2: dict[str, list] = {k: [] for k in RUNS}
    levels: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for fr, fs, ref, src, d0, gt in _pairs(net, scenes, num_sources, max_size, opts.refiner):
            r = diagnose_pair(net, fr, fs, _lines(ref, src, d0), gt, opts)
            for k, v in r["ca2"].items():
                ca2[k].append(v)
            for k, v in r["levels"].items():
                levels[k] = levels.get(k, np.zeros(4)) + np.array(v)
    report = {"ca<2% per source": {k: round(float(np.mean(v)), 4) for k, v in ca2.items()}, "pairs": len(ca2["network"])}
    report["network accuracy on inner truths (level.iteration)"] = {
        k: {"active": int(v[0]), "inner share": round(v[1] / max(v[0], 1), 3), "exact": round(v[2] / max(v[1], 1), 3),
            "within 1": round(v[3] / max(v[1], 1), 3)}
        for k, v in sorted(levels.items(), key=lambda kv: (-int(kv[0].split(".")[0]), int(kv[0].split(".")[1])))}
    return report


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import torch
    from dels_blender.core.config import SearchOptions, parse_iterations
    from dels_blender.core.weights_io import load_weights
    from training.evaluate import default_references, emit_report, load_folder, validation_scenes
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--val", type=int, default=4, help="number of validation scenes")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--scene", help="a folder with sparse/, images/, depth_gt/ instead of the validation split")
    ap.add_argument("--refs", type=int, default=5, help="with --scene: its first references of pairs.txt")
    ap.add_argument("--max-size", type=int, default=640, help="with --scene: longest image side")
    ap.add_argument("--sources", type=int, default=2, help="sources per reference")
    ap.add_argument("--weights")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--camera-error", metavar="PX,...",
                    help="report the network's tolerance of source-camera error of these pixel counts instead")
    ap.add_argument("--iterations", default="paper", type=parse_iterations, help="search iterations: a preset or I0,I1,I2")
    ap.add_argument("--no-subpartition", action="store_true",
                    help="the last partition's centre as the estimate (the paper's), no refinement inside it")
    ap.add_argument("--no-refiner", action="store_true",
                    help="leave out the weights' learned sub-pixel refiner (where the file has one): the search alone")
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args(argv)
    search = SearchOptions(iterations=args.iterations, subpartition=not args.no_subpartition,
                           refiner=not args.no_refiner)
    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.split("x"))
    net = load_weights(args.weights, "cpu")
    if args.scene:
        scene, gts = load_folder(args.scene)
        refs = [r for r in default_references(scene) if r in gts][:args.refs]
        scenes, max_size = [(scene, {r: gts[r] for r in refs})], args.max_size
    else:
        scenes, max_size = validation_scenes(args.val, w, h), 0
    if args.camera_error:
        pixels = [float(x) for x in args.camera_error.split(",")]
        report = camera_error_curve(net, scenes, args.sources, pixels, search, max_size)
    else:
        report = diagnose(net, scenes, args.sources, search, max_size)
    emit_report(report, args.json)


if __name__ == "__main__":
    main()
