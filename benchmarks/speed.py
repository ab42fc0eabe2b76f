"""Seconds and peak memory per depth map (1 reference, 4 sources) with fixed random weights of the
shipped architecture (the bundled file's config), so it runs before training is done.

    python benchmarks/speed.py                 # 640x480 and 1280x960 on CPU (and CUDA if present)
    python benchmarks/speed.py --sizes 640x480 --repeat 3 --threads 2
    python benchmarks/speed.py --no-refiner    # the same architecture, its refiner switched off
    python benchmarks/speed.py --no-propagation  # ... its propagation net switched off
    python benchmarks/speed.py --no-second-search  # one search per source, from the constant start
    python benchmarks/speed.py --no-multiview  # each source's correlation from its own pair alone

Each (size, device) runs in its own process so that peak RSS belongs to that run alone.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_run(width: int, height: int, device: str, repeat: int, threads: int, refiner: bool = True,
            propagate: bool = True, second_search: bool = True, smooth: bool = True, multiview: bool = True) -> dict:
    import resource
    import time

    import numpy as np
    import torch

    sys.path.insert(0, ROOT)
    from dels_blender.core.config import DelsConfig, FusionOptions, SearchOptions
    from dels_blender.core.models import DelsNet, ModelConfig
    from dels_blender.core.weights_io import BUNDLED, read_metadata
    from dels_blender.core.pipeline import reconstruct
    from dels_blender.core.scene import Scene, View

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = DelsNet(ModelConfig.from_dict(json.loads(read_metadata(BUNDLED)["config"]))).eval()
    rng = np.random.default_rng(0)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    views = []
    for i in range(5):
        T = np.eye(4)
        T[0, 3] = -0.1 * i  # cameras on a line, 10 cm apart, scene ~3 m away
        img = (rng.random((height, width, 3)) * 255).astype(np.uint8)
        views.append(View(f"v{i}.png", K, T, width, height, image=img))
    scene = Scene(views, pairs={"v0.png": ["v1.png", "v2.png", "v3.png", "v4.png"]})
    cfg = DelsConfig(num_sources=4, max_size=0, device=device, refs=["v0.png"], depth_hint=3.0,
                     search=SearchOptions(refiner=refiner, second_search=second_search, multiview=multiview), fusion=FusionOptions(fuse_all=False, propagate=propagate, smooth=smooth))
    times = []
    for _ in range(repeat + 1):  # the first run warms up
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        reconstruct(scene, cfg, model=net)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    times = times[1:]
    return dict(size=f"{width}x{height}", device=device, threads=torch.get_num_threads(),
                refiner=net.refiner is not None and refiner, propagation=net.propagation is not None and propagate,
                second_search=second_search, smoothing=smooth, multiview=multiview,
                seconds_median=round(float(np.median(times)), 2), seconds_all=[round(x, 2) for x in times],
                peak_rss_gb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2, 2),
                peak_cuda_gb=round(torch.cuda.max_memory_allocated() / 1024 ** 3, 2) if device == "cuda" else None)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="640x480,1280x960")
    ap.add_argument("--devices", default="auto", help="cpu, cuda or auto (cpu, plus cuda when present)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--no-refiner", action="store_true", help="switch the architecture's sub-pixel refiner off")
    ap.add_argument("--no-propagation", action="store_true", help="switch the architecture's propagation net off")
    ap.add_argument("--no-second-search", action="store_true", help="one search per source (no second search)")
    ap.add_argument("--no-smoothing", action="store_true", help="no plane smoothing of the depth map")
    ap.add_argument("--no-multiview", action="store_true", help="each source's correlation from its own pair alone")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        w, h, dev = args.child.split(":")
        print(json.dumps(one_run(int(w), int(h), dev, args.repeat, args.threads, not args.no_refiner,
                                 not args.no_propagation, not args.no_second_search, not args.no_smoothing,
                                 not args.no_multiview)))
        return
    devices = args.devices.split(",")
    if devices == ["auto"]:
        import torch
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"{'size':>10} {'device':>6} {'threads':>7} {'s/map (median)':>15} {'peak RSS GB':>12} {'peak CUDA GB':>12}")
    for size in args.sizes.split(","):
        w, h = size.split("x")
        for dev in devices:
            out = subprocess.run([sys.executable, __file__, "--child", f"{w}:{h}:{dev}", "--repeat", str(args.repeat),
                                  "--threads", str(args.threads)] + (["--no-refiner"] if args.no_refiner else [])
                                 + (["--no-propagation"] if args.no_propagation else [])
                                 + (["--no-second-search"] if args.no_second_search else [])
                                 + (["--no-smoothing"] if args.no_smoothing else [])
                                 + (["--no-multiview"] if args.no_multiview else []),
                                 capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{size:>10} {dev:>6} failed: {out.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{r['size']:>10} {r['device']:>6} {r['threads']:>7} {r['seconds_median']:>15} "
                  f"{r['peak_rss_gb']:>12} {str(r['peak_cuda_gb']):>12}   runs: {r['seconds_all']}"
                  f"{'   (refiner)' if r['refiner'] else ''}{'   (propagation)' if r['propagation'] else ''}"
                  f"{'   (second search)' if r['second_search'] else ''}{'   (smoothing)' if r['smoothing'] else ''}"
                  f"{'   (multi-view)' if r['multiview'] else ''}")


if __name__ == "__main__":
    main()
