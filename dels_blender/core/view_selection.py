"""Source views for a reference: pair lists, SfM co-visibility, or camera geometry.

Co-visibility score (MVSNet, Yao et al. 2018, view selection): for a source s and every sparse
point p seen by both the reference r and s, with theta_p the angle at p between the rays to the
two camera centres,
    score(s) = sum_p G(theta_p),  G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2)),
    theta0 = 5 deg, sigma = 1 deg for theta <= theta0, 10 deg above.
Without sparse points (or to fill up when too few sources share points) the same G is summed over
a grid of reference pixels placed at the reference's initial depth (`initial_depth`), counting
only those that project inside the source: this rewards both frustum overlap and a useful
triangulation angle. Such geometric candidates must also have optical axes within
`max_axis_angle` of the reference's and see the reference's frustum centre point.

Sources that cannot work are skipped with `warnings.warn`, never an exception: the same centre
as the reference (baseline below 1e-4 of the scene depth), or no overlap. Ties are broken by the
order of the views in the scene, so the result is deterministic.
"""
from __future__ import annotations

import warnings
from typing import Optional

import numpy as np

from .errors import DelsError
from .scene import Scene, View

THETA0 = 5.0
SIGMA1 = 1.0
SIGMA2 = 10.0
MAX_AXIS_ANGLE = 60.0     # degrees between optical axes for a geometric candidate
SAME_CENTRE_REL = 1e-4    # baseline / scene depth below which two centres are "the same"
GRID = 7                  # reference pixels per side for the geometric score


def triangulation_score(theta_deg: np.ndarray) -> np.ndarray:
    """MVSNet's piecewise Gaussian G(theta), theta in degrees."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta <= THETA0, SIGMA1, SIGMA2)
    return np.exp(-((theta - THETA0) ** 2) / (2.0 * sigma ** 2))


def _angles_deg(X: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """Angle at each point X [P, 3] between the rays to c1 and c2, degrees."""
    a = c1[None] - X
    b = c2[None] - X
    na = np.linalg.norm(a, axis=1)
    nb = np.linalg.norm(b, axis=1)
    cos = np.sum(a * b, axis=1) / np.maximum(na * nb, 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _scene_depth(ref: View, scene: Scene) -> float:
    """A depth for the reference's frustum: initial_depth, else the median distance to cameras."""
    from .initial_depth import initial_depth

    try:
        d = initial_depth(ref, scene, warn=False)
        if np.isfinite(d) and d > 0:
            return float(d)
    except DelsError:
        pass
    c = ref.projection_center()
    dist = [np.linalg.norm(v.projection_center() - c) for v in scene.views if v is not ref]
    dist = [x for x in dist if x > 0]
    return float(np.median(dist)) if dist else 1.0


def _ref_grid(ref: View, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """World points [GRID*GRID, 3] of a pixel grid at `depth`, and the frustum centre point [3]."""
    u = (np.arange(GRID) + 0.5) / GRID * ref.width
    v = (np.arange(GRID) + 0.5) / GRID * ref.height
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    pix = np.vstack([pix, [[ref.width / 2.0, ref.height / 2.0, 1.0]]])
    rays = pix @ np.linalg.inv(ref.K).T                       # z = 1 in the camera
    Xc = rays * depth
    Xw = (Xc - ref.t) @ ref.R                                # R^T (Xc - t)
    return Xw[:-1], Xw[-1]


def _inside_views(views: list[View], X: np.ndarray) -> np.ndarray:
    """[n, P]: which world points X [P, 3] project in front of and inside each view's image."""
    R = np.stack([v.R for v in views])
    t = np.stack([v.t for v in views])
    K = np.stack([np.asarray(v.K, dtype=np.float64) for v in views])
    Xc = X[None] @ R.transpose(0, 2, 1) + t[:, None]          # [n, P, 3]
    uvw = Xc @ K.transpose(0, 2, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
    W = np.array([float(w.width) for w in views])[:, None]
    H = np.array([float(w.height) for w in views])[:, None]
    return (Xc[..., 2] > 0) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)


def _inside(src: View, X: np.ndarray) -> np.ndarray:
    """Which world points X [P, 3] project in front of and inside the source image."""
    return _inside_views([src], X)[0]


def frustum_overlap(scene: Scene, ref: View) -> np.ndarray:
    """Per view of the scene, the share of the reference's pixel grid, placed at half, once and
    twice its scene depth, that the view sees (0 for the reference itself): which views can share
    image features with it, whatever their baseline."""
    depth = _scene_depth(ref, scene)
    X = np.concatenate([_ref_grid(ref, depth * f)[0] for f in (0.5, 1.0, 2.0)])   # [P, 3], equal thirds
    # all views at once: pair selection for hundreds of views calls this once per view
    share = _inside_views(scene.views, X).mean(axis=1)
    share[[i for i, w in enumerate(scene.views) if w is ref]] = 0.0
    return share


def covisibility_scores(scene: Scene, ref: View) -> dict[str, float]:
    """{source name: MVSNet score} over views sharing sparse points with the reference."""
    scores: dict[str, float] = {}
    if len(ref.point_ids) == 0:
        return scores
    c_ref = ref.projection_center()
    for src in scene.views:
        if src is ref or len(src.point_ids) == 0:
            continue
        _, i_ref, _ = np.intersect1d(ref.point_ids, src.point_ids, assume_unique=False,
                                     return_indices=True)
        if len(i_ref) == 0:
            continue
        theta = _angles_deg(ref.points3D[i_ref], c_ref, src.projection_center())
        scores[src.name] = float(np.sum(triangulation_score(theta)))
    return scores


def _geometric(ref: View, src: View, grid: np.ndarray, centre: np.ndarray,
               max_axis_angle: float) -> tuple[float, Optional[str]]:
    """(score, None) for a usable geometric candidate, else (0, reason)."""
    cos_axes = float(np.dot(ref.viewing_direction(), src.viewing_direction()))
    if np.degrees(np.arccos(np.clip(cos_axes, -1.0, 1.0))) > max_axis_angle:
        return 0.0, "viewing directions too different"
    inside = _inside(src, np.vstack([grid, centre[None]]))
    if not inside[-1] or not inside[:-1].any():
        return 0.0, "no overlap"
    theta = _angles_deg(grid[inside[:-1]], ref.projection_center(), src.projection_center())
    return float(np.sum(triangulation_score(theta))), None


def select_sources(scene: Scene, ref_name: str, num_sources: int = 6,
                   max_axis_angle: float = MAX_AXIS_ANGLE) -> list[str]:
    """Up to `num_sources` source view names for reference `ref_name`, best first.

    From scene.pairs when it lists the reference (its order kept, unusable entries skipped),
    else by co-visibility score, filled up by the geometric score when too few views share
    sparse points with the reference. Warns (never raises) about skipped sources and when fewer
    than requested (and available) are found.
    """
    try:
        ref = scene.view(ref_name)
    except KeyError:
        raise DelsError(f"unknown reference image '{ref_name}'") from None
    if num_sources <= 0:
        return []
    index = {v.name: i for i, v in enumerate(scene.views)}
    depth = _scene_depth(ref, scene)
    c_ref = ref.projection_center()
    same_centre_tol = SAME_CENTRE_REL * depth
    skipped: list[str] = []

    def same_centre(src: View) -> bool:
        return float(np.linalg.norm(src.projection_center() - c_ref)) <= same_centre_tol

    chosen: list[str] = []
    if scene.pairs is not None and ref_name in scene.pairs:
        shared = set(int(i) for i in ref.point_ids)
        grids = [_ref_grid(ref, depth * f)[0] for f in (0.5, 1.0, 2.0)]
        for name in scene.pairs[ref_name]:
            if len(chosen) >= num_sources:
                break
            if name == ref_name or name in chosen:
                continue
            if name not in index:
                skipped.append(f"{name} (not in the scene)")
                continue
            src = scene.views[index[name]]
            if same_centre(src):
                skipped.append(f"{name} (same centre as the reference)")
                continue
            covisible = bool(shared) and any(int(i) in shared for i in src.point_ids)
            if not covisible and not any(_inside(src, g).any() for g in grids):
                skipped.append(f"{name} (no overlap)")
                continue
            chosen.append(name)
        if skipped:
            warnings.warn(f"reference '{ref_name}': skipped listed sources "
                          + ", ".join(skipped[:8]) + (" ..." if len(skipped) > 8 else ""),
                          stacklevel=2)
        return chosen

    cov = covisibility_scores(scene, ref)
    ranked = []
    for name, s in cov.items():
        src = scene.views[index[name]]
        if same_centre(src):
            skipped.append(f"{name} (same centre as the reference)")
        elif s > 0:
            ranked.append((-s, index[name], name))
    chosen = [name for _, _, name in sorted(ranked)[:num_sources]]

    if len(chosen) < num_sources:
        grid, centre = _ref_grid(ref, depth)
        geo = []
        for i, src in enumerate(scene.views):
            if src is ref or src.name in chosen or src.name in cov:
                continue
            if same_centre(src):
                skipped.append(f"{src.name} (same centre as the reference)")
                continue
            s, reason = _geometric(ref, src, grid, centre, max_axis_angle)
            if reason is None and s > 0:
                geo.append((-s, i, src.name))
        chosen += [name for _, _, name in sorted(geo)[:num_sources - len(chosen)]]

    wanted = min(num_sources, len(scene.views) - 1)
    same = [s for s in skipped if "same centre" in s]
    if same or len(chosen) < wanted:
        msg = f"reference '{ref_name}': {len(chosen)} usable source view(s) of {wanted} wanted"
        if same:
            msg += "; skipped " + ", ".join(same[:8]) + (" ..." if len(same) > 8 else "")
        if len(chosen) < wanted:
            msg += "; the other views do not overlap it enough"
        warnings.warn(msg, stacklevel=2)
    return chosen
