"""Regenerate the bundled sample scene `dels_blender/samples/synth_room/` with `training.synth`.

    python -m training.make_sample [OUT_DIR]        # default: dels_blender/samples/synth_room

Seed and arguments are fixed, so the output is the committed sample (given the same numpy,
OpenCV and scikit-image, whose photographs are among the textures). The seed is from the
held-out validation split: the network never trained on this scene.

Writes OUT/images/view_00N.png (6 photos, 320 x 240), OUT/sparse/{cameras,images,points3D}.txt
(COLMAP text model, PINHOLE cameras, sparse points with their tracks) and OUT/depth_gt.npz:
`depth` [6, 240, 320] float16 (z in metres, 0 = no surface; relative rounding error < 0.05 %)
and `names` (the image names, in view order).
"""
from __future__ import annotations

import os
import shutil
import sys

import numpy as np

SEED = 10_000_127          # a room: boxes, tori, spheres; depths 1.9 .. 4.1 m in view 0
VIEWS, WIDTH, HEIGHT = 6, 320, 240
SUPERSAMPLE = 2            # anti-aliased photos (the depth is that of the pixel centre's ray)
NUM_POINTS = 1000          # sparse points to write
DEFAULT_OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                           "dels_blender", "samples", "synth_room")


def make_sample(out_dir: str = DEFAULT_OUT) -> str:
    from training import synth

    scene = synth.make_scene(SEED, VIEWS, WIDTH, HEIGHT, supersample=SUPERSAMPLE)
    for sub in ("images", "sparse", "depth_gt"):
        shutil.rmtree(os.path.join(out_dir, sub), ignore_errors=True)
    synth.write_scene_colmap(scene, out_dir, num_points=NUM_POINTS)
    shutil.rmtree(os.path.join(out_dir, "depth_gt"))      # per-view .npy: replaced by one .npz
    np.savez_compressed(os.path.join(out_dir, "depth_gt.npz"),
                        depth=scene.depths.astype(np.float16),
                        names=np.array([v.name for v in scene.views]))
    return out_dir


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = make_sample(argv[0] if argv else DEFAULT_OUT)
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(out) for f in fs)
    print(f"wrote {out}: seed {SEED}, {VIEWS} views {WIDTH}x{HEIGHT}, {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
