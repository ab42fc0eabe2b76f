"""The DELS search's initial constant depth for a reference view (no depth range used elsewhere).

In order of preference:
1. the mean of the smallest and largest depth of the sparse points the view sees (paper:
   "the mean of the sparse points' depth range"; points behind the camera are ignored);
2. the user's depth hint (for models without sparse points);
3. View.depth_range from the input format (MVSNet cam files), its mean;
4. the depth in this view of the point closest to all cameras' optical axes in the least-squares
   sense, sum_i (I - d_i d_i^T) X = sum_i (I - d_i d_i^T) c_i (object-centred captures such as
   `middlebury_*`);
5. where the axes are (nearly) parallel or meet behind the view: BASELINE_MULTIPLE times the median
   distance from the view's centre to its nearest other centres, with a warning. The search does not
   need a close start (on the validation split a start at a fifth of the median depth scores as the
   median itself: MODEL.md, Session 38), and captures put their cameras about a tenth of the scene's
   depth apart (the generator: 2-60 %). DelsError only for a single camera or one shared centre.
"""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from .errors import DelsError
from .scene import Scene, View

log = logging.getLogger("dels_blender")

# smallest / largest eigenvalue of sum_i (I - d_i d_i^T) below which the axes count as parallel
# (two cameras: tan^2(angle / 2), i.e. about 3.6 degrees between their axes)
MIN_AXES_CONDITION = 1e-3
# the start depth for parallel axes, in multiples of the distance to the nearest cameras
BASELINE_MULTIPLE = 10.0
BASELINE_NEIGHBOURS = 4
START_SOURCES = ("sparse points", "depth hint", "depth range", "camera axes", "baseline")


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


def initial_depth(view: View, scene: Scene, depth_hint: Optional[float] = None, warn: bool = True) -> float:
    """Initial constant depth (in the model's units) for `view` as the reference; warn=False leaves the
    warning of the baseline guess (5. above) to the caller that starts a search from it."""
    return start_depth(view, scene, depth_hint, warn)[0]


def start_depth(view: View, scene: Scene, depth_hint: Optional[float] = None,
                warn: bool = True) -> tuple[float, str]:
    """initial_depth and where it came from: one of START_SOURCES, in the order of the module's list."""
    rng = sparse_depth_range(view)
    if rng is not None:
        return 0.5 * (rng[0] + rng[1]), "sparse points"
    if depth_hint is not None:
        if not (np.isfinite(depth_hint) and depth_hint > 0):
            raise DelsError(f"the depth hint must be a positive number, got {depth_hint}")
        return float(depth_hint), "depth hint"
    if view.depth_range is not None and view.depth_range[1] > 0:
        lo, hi = view.depth_range
        return 0.5 * (max(float(lo), 0.0) + float(hi)), "depth range"
    if len(scene.views) < 2:
        raise DelsError("cannot guess the scene depth from a single camera without sparse "
                        "points; give a depth hint")
    try:
        X = axes_closest_point(scene.views)
        z = float((view.R @ X + view.t)[2])
        if np.isfinite(z) and z > 0:
            return z, "camera axes"
        why = "the point the cameras look at is behind it"
    except DelsError:
        why = "the cameras' optical axes are (nearly) parallel"
    z = BASELINE_MULTIPLE * baseline(view, scene)
    if warn:
        log.warning("'%s': %s and there are no sparse points, so the search starts at %.4g (%g times the distance "
                    "to the nearest cameras); give a depth hint if the scene is far nearer or farther",
                    view.name, why, z, BASELINE_MULTIPLE)
    return z, "baseline"


def baseline(view: View, scene: Scene) -> float:
    """Median distance from the view's centre to the BASELINE_NEIGHBOURS nearest other camera centres;
    DelsError when they all coincide with it (no depth can be triangulated)."""
    c = view.projection_center()
    d = np.sort([np.linalg.norm(v.projection_center() - c) for v in scene.views if v.name != view.name])
    b = float(np.median(d[:BASELINE_NEIGHBOURS])) if len(d) else 0.0
    if not np.isfinite(b) or b <= 1e-12 * max(1.0, float(np.linalg.norm(c))):
        raise DelsError(f"cannot guess the scene depth for '{view.name}': the cameras share one centre "
                        "and there are no sparse points; give a depth hint")
    return b
