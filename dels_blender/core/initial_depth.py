"""The DELS search's initial constant depth for a reference view (no depth range used elsewhere).

In order of preference:
1. the mean of the smallest and largest depth of the sparse points the view sees (paper:
   "the mean of the sparse points' depth range"; points behind the camera are ignored);
2. the user's depth hint (for models without sparse points);
3. View.depth_range from the input format (MVSNet cam files), its mean;
4. the depth in this view of the point closest to all cameras' optical axes in the least-squares
   sense, sum_i (I - d_i d_i^T) X = sum_i (I - d_i d_i^T) c_i (object-centred captures such as
   `middlebury_*`); DelsError when the axes are (nearly) parallel or the point is behind the view.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .errors import DelsError
from .scene import Scene, View

# smallest / largest eigenvalue of sum_i (I - d_i d_i^T) below which the axes count as parallel
# (two cameras: tan^2(angle / 2), i.e. about 3.6 degrees between their axes)
MIN_AXES_CONDITION = 1e-3


def sparse_depth_range(view: View) -> Optional[tuple[float, float]]:
    """(min, max) depth of the view's sparse points in front of it, or None."""
    d = view.point_depths()
    d = d[np.isfinite(d) & (d > 0)]
    if len(d) == 0:
        return None
    return float(d.min()), float(d.max())


def axes_closest_point(views: list[View]) -> np.ndarray:
    """World point closest to all optical axes (least squares); DelsError when degenerate."""
    if len(views) < 2:
        raise DelsError("cannot guess the scene depth from a single camera without sparse "
                        "points; give a depth hint")
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for v in views:
        d = v.viewing_direction()
        d = d / np.linalg.norm(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ v.projection_center()
    w = np.linalg.eigvalsh(A)
    if not np.all(np.isfinite(w)) or w[-1] <= 0 or w[0] / w[-1] < MIN_AXES_CONDITION:
        raise DelsError("cannot guess the scene depth: the cameras' optical axes are (nearly) "
                        "parallel and there are no sparse points; give a depth hint")
    return np.linalg.solve(A, b)


def initial_depth(view: View, scene: Scene, depth_hint: Optional[float] = None) -> float:
    """Initial constant depth (in the model's units) for `view` as the reference."""
    rng = sparse_depth_range(view)
    if rng is not None:
        return 0.5 * (rng[0] + rng[1])
    if depth_hint is not None:
        if not (np.isfinite(depth_hint) and depth_hint > 0):
            raise DelsError(f"the depth hint must be a positive number, got {depth_hint}")
        return float(depth_hint)
    if view.depth_range is not None and view.depth_range[1] > 0:
        lo, hi = view.depth_range
        return 0.5 * (max(float(lo), 0.0) + float(hi))
    X = axes_closest_point(scene.views)
    z = float((view.R @ X + view.t)[2])
    if not np.isfinite(z) or z <= 0:
        raise DelsError(f"cannot guess the scene depth for '{view.name}': the point the cameras "
                        "look at is behind it and there are no sparse points; give a depth hint")
    return z
