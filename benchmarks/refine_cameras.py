"""Seconds and peak memory of the optional camera refinement (`--refine-cameras`) on a COLMAP scene.

    python benchmarks/refine_cameras.py                                # the bundled sample, 6 views
    python benchmarks/refine_cameras.py --scene ../shared/data/sun3d_room --repeat 3 --threads 2
    python benchmarks/refine_cameras.py --scene ../shared/data/middlebury_temple_ring --auto   # the default's check

Each run is its own process, so that the peak RSS belongs to that run alone. Prints one JSON line
per run and the median.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_run(scene_dir: str, threads: int, auto: bool = False) -> dict:
    import resource
    import time

    sys.path.insert(0, ROOT)
    from dels_blender.core.camera_refinement import AUTO_OFF_PX, refine_cameras
    from dels_blender.core.io import read_colmap

    scene = read_colmap(os.path.join(scene_dir, "sparse"), os.path.join(scene_dir, "images"))
    t = time.perf_counter()
    _, rep = refine_cameras(scene, threads=threads, only_if_off_px=AUTO_OFF_PX if auto else None)
    secs = time.perf_counter() - t
    return dict(views=len(scene.views), seconds=round(secs, 2), refined=len(rep.refined),
                epipolar_px=rep.epipolar_px,
                reprojection_px=[rep.reprojection_before_px, rep.reprojection_after_px],
                peak_rss_gb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2, 3))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=os.path.join(ROOT, "dels_blender", "samples", "synth_room"),
                    help="folder with sparse/ and images/")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="pycolmap threads (0 = all cores)")
    ap.add_argument("--auto", action="store_true",
                    help="the pipeline's default mode: check the cameras first, refine only where they are off")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one_run(args.scene, args.threads, args.auto)))
        return 0
    runs = []
    for _ in range(args.repeat):
        cmd = [sys.executable, __file__, "--one", "--scene", args.scene, "--threads", str(args.threads)]
        out = subprocess.run(cmd + (["--auto"] if args.auto else []), capture_output=True, text=True, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(runs[-1]))
    secs = sorted(r["seconds"] for r in runs)
    print(f"{os.path.basename(os.path.normpath(args.scene))}: {runs[0]['views']} views, median "
          f"{secs[len(secs) // 2]:.1f} s ({', '.join(f'{s:.1f}' for s in secs)}), "
          f"peak {max(r['peak_rss_gb'] for r in runs):.2f} GB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
