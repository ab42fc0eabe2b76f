"""What `pipeline.reconstruct` returns: per-view depth/confidence and the fused point cloud."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .scene import Scene


@dataclass
class PointCloud:
    """xyz [P, 3] float32 world, rgb [P, 3] uint8, confidence [P] float32, normal [P, 3] float32."""

    xyz: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    normal: np.ndarray

    @staticmethod
    def empty() -> "PointCloud":
        return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                          np.zeros((0,), np.float32), np.zeros((0, 3), np.float32))

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class ViewResult:
    """One reference view's fused depth map at the processed resolution.

    depth [H, W] float32 in model units (z along the camera axis), 0 where there is no estimate
    (after the β filter); confidence [H, W] float32 in [0, 1]; K [3, 3] and cam_from_world [4, 4]
    at the processed resolution; image [H, W, 3] uint8 the processed photo; sources: names used.
    points: this view's own cloud (depth > 0 pixels, back-projected).
    """

    name: str
    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    image: np.ndarray
    sources: list[str]
    seconds: float
    points: PointCloud = field(default_factory=PointCloud.empty)
    # per-source estimates before fusion, kept only on request (evaluation): dicts with
    # source, depth [H, W], confidence [H, W], delta_depth [H, W], the source's K and cam_from_world
    # at the processed resolution
    candidates: list = field(default_factory=list)

    @property
    def stem(self) -> str:
        import os
        return os.path.splitext(os.path.basename(self.name))[0]


@dataclass
class ReconstructionResult:
    views: list[ViewResult]
    fused: PointCloud
    summary: dict
    # the scene with the refined cameras, when DelsConfig.refine_cameras asked for them
    refined_scene: Optional[Scene] = None
