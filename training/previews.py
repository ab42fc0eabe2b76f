"""The model card's preview sheets of real photographs (docs/model/*.jpg), reproducibly.

    python -m training.previews --data ../shared/data --out docs/model [--weights FILE]

sun3d_previews.jpg: 4 references of sun3d_room (every 5th line of pairs.txt, 4 sources, 640 px),
each row photo | estimate | ground truth | confidence, depth colours on the ground truth's 2-98 %
range, on the given cameras (--refine-cameras off); sun3d_refined_previews.jpg: the same with the cameras refined
first (--refine-cameras on; the default "auto" refines sun3d's too).
middlebury_previews.jpg: temple view 1 and dino view 9 (no sparse points: the start depth is
the point closest to all optical axes), each row photo | estimate | confidence.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROWS_SUN3D = 4
MIDDLEBURY = (("middlebury_temple_ring", "templeSR0001.png"), ("middlebury_dino_ring", "dinoSR0009.png"))


def _row(strip: np.ndarray, height: int = 240) -> np.ndarray:
    """A strip of images side by side, scaled to `height`."""
    import cv2
    w = int(round(strip.shape[1] * height / strip.shape[0]))
    return cv2.resize(strip, (w, height), interpolation=cv2.INTER_AREA)


def _sheet(rows: list[np.ndarray]) -> np.ndarray:
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255)
                           for r in rows], 0)


def _write_jpg(path: str, rgb: np.ndarray) -> None:
    import cv2
    tmp = path + ".tmp.jpg"
    if not cv2.imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85]):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)


def sun3d_sheet(root: str, model, refine_cameras: str = "off") -> np.ndarray:
    from dels_blender.core.config import DelsConfig, FusionOptions
    from dels_blender.core.pipeline import reconstruct
    from .evaluate import gt_at, load_folder, preview_strip
    scene, gts = load_folder(root)
    refs = list(scene.pairs)[::5][:ROWS_SUN3D]
    cfg = DelsConfig(num_sources=4, max_size=640, device="cpu", refs=refs, fusion=FusionOptions(fuse_all=False),
                     refine_cameras=refine_cameras)
    res = reconstruct(scene, cfg, model=model)
    return _sheet([_row(preview_strip(vr, gt_at(gts[vr.name], vr.depth.shape))) for vr in res.views])


def middlebury_sheet(data: str, model) -> np.ndarray:
    from dels_blender.core.config import DelsConfig, FusionOptions
    from dels_blender.core.depth_colors import colorize_confidence, colorize_depth
    from dels_blender.core.io import read_colmap
    from dels_blender.core.pipeline import reconstruct
    rows = []
    for folder, ref in MIDDLEBURY:
        root = os.path.join(data, folder)
        scene = read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))
        cfg = DelsConfig(num_sources=4, max_size=640, device="cpu", refs=[ref], fusion=FusionOptions(fuse_all=False))
        vr = reconstruct(scene, cfg, model=model).views[0]
        d = vr.depth[vr.depth > 0]
        near, far = np.percentile(d, [2, 98]) if d.size else (None, None)
        rows.append(_row(np.concatenate([vr.image, colorize_depth(vr.depth, near, far),
                                         colorize_confidence(vr.confidence)], 1)))
    return _sheet(rows)


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from dels_blender.core.weights_io import load_weights
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=os.path.join("..", "shared", "data"))
    ap.add_argument("--out", default=os.path.join("docs", "model"))
    ap.add_argument("--weights")
    args = ap.parse_args(argv)
    model = load_weights(args.weights, "cpu").eval()
    os.makedirs(args.out, exist_ok=True)
    _write_jpg(os.path.join(args.out, "sun3d_previews.jpg"), sun3d_sheet(os.path.join(args.data, "sun3d_room"), model))
    _write_jpg(os.path.join(args.out, "sun3d_refined_previews.jpg"),
               sun3d_sheet(os.path.join(args.data, "sun3d_room"), model, refine_cameras="on"))
    _write_jpg(os.path.join(args.out, "middlebury_previews.jpg"), middlebury_sheet(args.data, model))
    print(f"wrote {args.out}/sun3d_previews.jpg, sun3d_refined_previews.jpg and middlebury_previews.jpg")


if __name__ == "__main__":
    sys.exit(main())
