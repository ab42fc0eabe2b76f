"""Image loading and resizing with exactly scaled intrinsics.

Pixel convention (COLMAP's, see `core.scene`): the first pixel's centre is at (0.5, 0.5), i.e.
pixel (i, j) covers the square [i, i+1] x [j, j+1] in the coordinates K maps to. Resizing an
image from (W, H) to (w, h) with an area-preserving filter maps those continuous coordinates by
u' = sx * u, v' = sy * v with sx = w / W, sy = h / H, so K becomes exactly
fx' = sx fx, cx' = sx cx, fy' = sy fy, cy' = sy cy (no half-pixel shifts). Cropping the right or
bottom edge leaves K unchanged.
"""
from __future__ import annotations

import dataclasses
import os
import struct
from typing import Optional

import numpy as np

from ..errors import DelsError
from ..scene import View

SIZE_MULTIPLE = 8  # networks use 1/4 levels plus one more U-Net downsampling


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy) under the pixel-centre-at-0.5 convention."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, :] *= sx   # fx, skew, cx
    K2[1, :] *= sy   # fy, cy
    return K2


def _png_size(head: bytes) -> Optional[tuple[int, int]]:
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    return None


def _jpeg_size(f) -> Optional[tuple[int, int]]:
    f.seek(0)
    if f.read(2) != b"\xff\xd8":
        return None
    while True:
        b = f.read(1)
        while b and b != b"\xff":
            b = f.read(1)
        while b == b"\xff":
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue  # markers without a length
        seg = f.read(2)
        if len(seg) < 2:
            return None
        length = struct.unpack(">H", seg)[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            data = f.read(5)
            if len(data) < 5:
                return None
            h, w = struct.unpack(">HH", data[1:5])
            return int(w), int(h)
        f.seek(length - 2, 1)


def image_size(path: str) -> tuple[int, int]:
    """(width, height) of an image file, from its header for PNG/JPEG (no decoding), else decoded.

    The raw pixel layout is reported (EXIF orientation is ignored, as in `load_image`).
    """
    if not os.path.isfile(path):
        raise DelsError(f"image not found: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(32)
            size = _png_size(head)
            if size is None:
                size = _jpeg_size(f)
    except OSError as e:
        raise DelsError(f"cannot read image {path}: {e.strerror or e}") from None
    if size is not None and size[0] > 0 and size[1] > 0:
        return size
    img = load_image(path)
    return img.shape[1], img.shape[0]


def load_image(path: str) -> np.ndarray:
    """[H, W, 3] uint8 RGB. Grey images are expanded, alpha dropped, 16 bit reduced to 8 bit.

    Read through np.fromfile + cv2.imdecode so non-ASCII paths work on Windows; EXIF orientation
    is ignored so the pixels keep the layout the camera model (COLMAP) refers to.
    """
    import cv2

    if not os.path.isfile(path):
        raise DelsError(f"image not found: {path}")
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise DelsError(f"cannot read image {path}: {e.strerror or e}") from None
    img = None
    if buf.size:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise DelsError(f"cannot decode image (corrupt or unsupported format): {path}")
    return np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB


def _check_size_and_scale(view: View, w: int, h: int, what: str) -> np.ndarray:
    """K for an image of size (w, h) holding the view's camera of size (width, height)."""
    W, H = int(view.width), int(view.height)
    if (w, h) == (W, H):
        return np.array(view.K, dtype=np.float64, copy=True)
    # a uniformly resized copy: same aspect ratio up to one pixel of rounding
    if W <= 0 or H <= 0 or abs(w * H - h * W) > max(W, H):
        raise DelsError(
            f"image {what} is {w}x{h} but its camera is {W}x{H} (different aspect ratio); "
            "use the images the cameras were solved with")
    return scale_intrinsics(view.K, w / W, h / H)


def load_view_image(view: View) -> View:
    """A copy of `view` with .image loaded (RGB uint8) and K/width/height matching its pixels.

    When the file is a uniformly resized copy of the image the camera was solved with, K is
    scaled exactly by (w / width, h / height); a different aspect ratio raises DelsError.
    """
    if view.image is not None:
        img = np.asarray(view.image)
        what = f"'{view.name}'"
    elif view.image_path:
        img = load_image(view.image_path)
        what = view.image_path
    else:
        raise DelsError(f"view '{view.name}' has neither pixels nor an image path")
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise DelsError(f"image {what} must be RGB uint8 [H, W, 3], got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    K = _check_size_and_scale(view, w, h, what)
    return dataclasses.replace(view, image=img, K=K, width=int(w), height=int(h))


def prepare_view(view: View, max_size: Optional[int], multiple: int = SIZE_MULTIPLE) -> View:
    """Load the view's image, downscale it so its longest side is <= max_size, crop to /multiple.

    max_size: None or 0 keeps the resolution. Downscaling uses cv2.INTER_AREA and scales K by
    sx = new_w / old_w (fx, cx) and sy = new_h / old_h (fy, cy) exactly; the crop removes the
    right/bottom columns/rows beyond a multiple of `multiple` and leaves K unchanged.
    Returns a new View; the input is not modified.
    """
    import cv2

    v = load_view_image(view)
    img, K = v.image, v.K
    h, w = img.shape[:2]
    if max_size and max(w, h) > max_size:
        s = max_size / max(w, h)
        nw = min(max_size, max(1, int(round(w * s))))
        nh = min(max_size, max(1, int(round(h * s))))
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
        K = scale_intrinsics(K, nw / w, nh / h)
        w, h = nw, nh
    w8, h8 = (w // multiple) * multiple, (h // multiple) * multiple
    if w8 == 0 or h8 == 0:
        raise DelsError(f"image '{view.name}' is too small ({w}x{h}); need at least "
                        f"{multiple}x{multiple} pixels")
    if (w8, h8) != (w, h):
        img = img[:h8, :w8]
    return dataclasses.replace(v, image=np.ascontiguousarray(img), K=K, width=w8, height=h8)
