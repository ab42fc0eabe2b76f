"""pycolmap steps used by the camera operators (no bpy): undistortion and photo solving."""
from __future__ import annotations

import os

from ..core.colmap_tasks import CancelWatch, one_line, require_pycolmap
from ..core.errors import Cancelled, DelsError


def find_image_dir(sparse_dir: str) -> str | None:
    """Guess the photo folder of a COLMAP model: images/ next to sparse/ or next to the model."""
    d = os.path.normpath(sparse_dir)
    for cand in (os.path.join(d, "images"), os.path.join(os.path.dirname(d), "images"),
                 os.path.join(os.path.dirname(os.path.dirname(d)), "images")):
        if os.path.isdir(cand):
            return cand
    return None


def solve(photo_dir: str, out_dir: str, progress, cancel) -> str:
    """Photos -> SIFT features, exhaustive matching, incremental mapping (pycolmap).
    Returns the folder of the largest model (still distorted; the core's reader undistorts)."""
    pycolmap = require_pycolmap()
    exts = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
    photos = [f for f in sorted(os.listdir(photo_dir)) if f.lower().endswith(exts)] \
        if os.path.isdir(photo_dir) else []
    if len(photos) < 2:
        raise DelsError(f"Need at least two photos in {photo_dir}")
    os.makedirs(out_dir, exist_ok=True)
    db = os.path.join(out_dir, "database.db")
    if os.path.exists(db):
        os.remove(db)
    token = pycolmap.CancellationToken()

    def check():
        if cancel():
            raise Cancelled()

    with CancelWatch(cancel, token):
        try:
            progress(0.02, f"Extracting features from {len(photos)} photos")
            pycolmap.extract_features(db, photo_dir, image_names=photos,
                                      camera_mode=pycolmap.CameraMode.AUTO,
                                      cancellation_token=token)
            check()
            progress(0.3, "Matching features")
            pycolmap.match_exhaustive(db, cancellation_token=token)
            check()
            progress(0.5, "Solving cameras")
            count = [0]

            def next_image():
                count[0] += 1
                progress(0.5 + 0.35 * min(1.0, count[0] / len(photos)),
                         f"Registered {count[0]} / {len(photos)} photos")

            maps = pycolmap.incremental_mapping(db, photo_dir, os.path.join(out_dir, "sparse"),
                                                next_image_callback=next_image,
                                                cancellation_token=token)
        except Cancelled:
            raise
        except Exception as e:
            check()
            raise DelsError(f"Solving cameras failed: {one_line(e)}") from None
        check()
        if not maps:
            raise DelsError("Could not solve cameras: no two photos matched well enough")
        best = max(maps.values(), key=lambda r: r.num_reg_images())
        if best.num_reg_images() < 2:
            raise DelsError("Could not solve cameras: fewer than two photos registered")
        model = os.path.join(out_dir, "model")
        os.makedirs(model, exist_ok=True)
        best.write(model)
    return model
