"""Command line: reconstruct a COLMAP model or an MVSNet folder without Blender.

    python -m dels_blender.core reconstruct --colmap SPARSE_DIR --images IMAGE_DIR --out OUT_DIR
    python -m dels_blender.core reconstruct --mvsnet DIR --out OUT_DIR
Bad input: one line on stderr, exit status 2; nothing written before is destroyed.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

from .config import DelsConfig, FusionOptions, ITERATION_PRESETS, REFINE_MODES, SearchOptions
from .errors import Cancelled, DelsError
from .switches import add_switches, switched_off


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m dels_blender.core", description="DELS-MVS multi-view stereo")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reconstruct", help="depth maps, confidences and a fused point cloud")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--colmap", metavar="SPARSE_DIR", help="COLMAP model folder (binary or text)")
    src.add_argument("--mvsnet", metavar="DIR", help="MVSNet-style folder (images/, cams/, pair.txt)")
    r.add_argument("--images", metavar="IMAGE_DIR", help="image folder (with --colmap)")
    r.add_argument("--out", required=True, metavar="OUT_DIR")
    r.add_argument("--refs", help="reference image names, comma separated (default: all)")
    r.add_argument("--pairs", help="pair.txt (MVSNet) or pairs.txt (ref src...) choosing the sources")
    r.add_argument("--num-sources", type=int, default=6)
    r.add_argument("--max-size", type=int, default=640, help="longest image side (0 = full size)")
    r.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    r.add_argument("--weights", help="weights file (default: the bundled one)")
    r.add_argument("--depth-hint", type=float, help="initial depth when the model has no sparse points")
    r.add_argument("--iterations", default="paper", choices=sorted(ITERATION_PRESETS))
    add_switches(r)
    r.add_argument("--refine-cameras", nargs="?", const="on", default="auto", choices=REFINE_MODES,
                   help="re-estimate the poses against the photos first (pycolmap: SIFT, matching, bundle "
                        "adjustment; for poses from a tracker, a phone or another program) and write "
                        "OUT/refined_cameras/: 'on' (the flag alone), 'auto' (the default: only where the "
                        "photos' matches lie more than 1 px from the given cameras' epipolar lines) or 'off'")
    r.add_argument("--beta", type=float, default=FusionOptions.beta, help="confidence filter")
    r.add_argument("--threads", type=int, default=0, help="CPU threads (0 = torch default)")
    r.add_argument("--no-fuse", action="store_true", help="skip the multi-view fused cloud")
    r.add_argument("--quiet", action="store_true")
    return ap


def _progress_bar(quiet: bool):
    if quiet:
        return None, lambda: None
    from tqdm import tqdm
    bar = tqdm(total=1000, unit="‰", bar_format="{l_bar}{bar}| {elapsed}<{remaining} {postfix}")

    def progress(frac, msg):
        bar.n = int(frac * 1000)
        bar.set_postfix_str(msg, refresh=False)
        bar.refresh()
    return progress, bar.close


def run_reconstruct(args) -> int:
    from .io import read_colmap, read_mvsnet, read_pairs
    from .outputs import write_result
    from .pipeline import reconstruct

    if args.colmap:
        if not args.images:
            raise DelsError("--colmap needs --images IMAGE_DIR")
        scene = read_colmap(args.colmap, args.images, undistort_dir=os.path.join(args.out, "undistorted"))
    else:
        scene = read_mvsnet(args.mvsnet)
    if args.pairs:
        if not os.path.isfile(args.pairs):
            raise DelsError(f"pairs file not found: {args.pairs}")
        scene.pairs = read_pairs(args.pairs, scene.names())
    cfg = DelsConfig(num_sources=args.num_sources, max_size=args.max_size, device=args.device,
                     weights=args.weights, depth_hint=args.depth_hint,
                     refs=[s.strip() for s in args.refs.split(",") if s.strip()] if args.refs else None,
                     threads=args.threads, refine_cameras=args.refine_cameras,
                     search=SearchOptions(iterations=ITERATION_PRESETS[args.iterations],
                                         **switched_off(args, "search")),
                     fusion=FusionOptions(beta=args.beta, fuse_all=not args.no_fuse, **switched_off(args, "fusion")))
    progress, close = _progress_bar(args.quiet)
    try:
        result = reconstruct(scene, cfg, progress=progress)
    finally:
        close()
    write_result(result, args.out)
    s = result.summary
    peak = f", peak {s['peak_rss_gb']:.2f} GB" if s.get("peak_rss_gb") is not None else ""
    if s.get("camera_refinement"):
        from .camera_refinement import RefinementReport
        print(RefinementReport(**s["camera_refinement"]).line())
    print(f"{len(result.views)} depth maps, {s['fused_points']} fused points, "
          f"{s['seconds_total']:.1f} s{peak} -> {args.out}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO,
                        format="%(levelname)s: %(message)s")
    try:
        if args.cmd == "reconstruct":
            return run_reconstruct(args)
    except DelsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Cancelled:
        print("cancelled", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 1
