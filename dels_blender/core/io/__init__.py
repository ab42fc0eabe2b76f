"""Scene input: COLMAP and MVSNet readers/writers, image loading and exact intrinsics scaling.

`colmap` and `mvsnet` import pycolmap / cv2 only inside their functions' modules, so importing
this package itself is cheap.
"""
from __future__ import annotations

__all__ = [
    "read_colmap", "write_colmap_text",
    "read_mvsnet", "write_mvsnet", "read_pair_txt", "read_pairs_list", "read_pairs",
    "load_image", "load_view_image", "prepare_view", "image_size",
]


def __getattr__(name):  # lazy re-exports (PEP 562): no pycolmap/cv2 import until used
    if name in ("read_colmap", "write_colmap_text"):
        from . import colmap
        return getattr(colmap, name)
    if name in ("read_mvsnet", "write_mvsnet", "read_pair_txt", "read_pairs_list", "read_pairs"):
        from . import mvsnet
        return getattr(mvsnet, name)
    if name in ("load_image", "load_view_image", "prepare_view", "image_size"):
        from . import images
        return getattr(images, name)
    raise AttributeError(name)
