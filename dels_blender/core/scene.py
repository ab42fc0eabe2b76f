"""Scene and View: images with pinhole cameras in OpenCV axes (x right, y down, z forward).

Pixel convention (COLMAP's): the centre of the first pixel is at (0.5, 0.5), so a pixel at
column i, row j has its centre at (i + 0.5, j + 0.5) in the coordinates K maps to. Under this
convention resizing an image by (sx, sy) scales K exactly: fx, cx by sx and fy, cy by sy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np


@dataclass
class View:
    """One photograph and its camera.

    name: image name as in the model (e.g. "frame-000935.png").
    K: [3, 3] float64 intrinsics at the size (width, height).
    cam_from_world: [4, 4] float64, OpenCV axes.
    width, height: image size in pixels that K refers to.
    image: [H, W, 3] uint8 RGB or None until loaded (load with `load_image`).
    image_path: where the pixels come from (None for in-memory images).
    points3D: [P, 3] float64 world points seen by this view (may be empty).
    point_ids: [P] int64 ids of those points (for co-visibility), may be empty.
    depth_range: (min, max) depth of the scene in this view when the input format states one
        (the MVSNet cam file's depth line), else None; only used for the initial depth.
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    image: Optional[np.ndarray] = None
    image_path: Optional[str] = None
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    depth_range: Optional[tuple[float, float]] = None

    @property
    def stem(self) -> str:
        import os
        return os.path.splitext(os.path.basename(self.name))[0]

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:3, 3]

    def projection_center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def viewing_direction(self) -> np.ndarray:
        """Optical axis (+z of the camera) in world coordinates."""
        return self.R.T @ np.array([0.0, 0.0, 1.0])

    def point_depths(self) -> np.ndarray:
        """Depths (z in this camera) of the sparse points this view sees."""
        if len(self.points3D) == 0:
            return np.zeros((0,))
        return (self.points3D @ self.R.T + self.t)[:, 2]


@dataclass
class Scene:
    """Views plus optional per-reference source lists (e.g. from pair.txt).

    pairs: {reference name: [source names, best first]} or None to let view selection decide.
    """

    views: list[View]
    pairs: Optional[dict[str, list[str]]] = None

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(name)

    def names(self) -> list[str]:
        return [v.name for v in self.views]


ProgressFn = Callable[[float, str], None]
"""progress(fraction in [0, 1], message)."""
