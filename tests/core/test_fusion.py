"""Geometry-aware fusion on hand-made candidates, and multi-view point fusion."""
import numpy as np
import torch

from dels_blender.core.config import FusionOptions
from dels_blender.core.fusion import fuse_candidates, fuse_views, view_points
from .analytic import intrinsics, look_at, plane_depth


def cands(*rows):
    """rows of (depth, confidence, ΔD, valid) for a 1x1 image."""
    t = lambda i, dt=torch.float32: torch.tensor([[[r[i]]] for r in rows], dtype=dt)
    return t(0), t(1), t(2), t(3, torch.bool)


def test_occluded_coarse_and_fine_sources():
    # occluded source: low confidence, wrong depth; coarse: right depth, wide ΔD; fine: narrow ΔD
    d, c, dd, v = cands((3.0, 0.05, 0.001, True), (2.01, 0.9, 0.5, True), (2.0, 0.8, 0.02, True))
    D, C = fuse_candidates(d, c, dd, v, omega=0.2, eta=0.01)
    # the fine one is n*; the coarse one is within 1 % and averaged in; the occluded one is not
    assert abs(float(D) - (2.0 + 2.01) / 2) < 1e-6
    assert abs(float(C) - (0.9 + 0.8) / 2) < 1e-6


def test_finest_confident_candidate_wins_over_finer_unconfident():
    d, c, dd, v = cands((5.0, 0.1, 0.001, True), (4.0, 0.6, 0.1, True), (4.5, 0.7, 0.2, True))
    D, C = fuse_candidates(d, c, dd, v, omega=0.2, eta=0.01)
    assert float(D) == 4.0 and abs(float(C) - 0.6) < 1e-6


def test_no_confident_candidate_takes_the_most_confident():
    d, c, dd, v = cands((5.0, 0.1, 0.001, True), (4.0, 0.15, 0.1, True), (9.0, 0.9, 0.1, False))
    D, C = fuse_candidates(d, c, dd, v, omega=0.2, eta=0.01)
    assert float(D) == 4.0  # the invalid one never counts, however confident


def test_nothing_valid_gives_no_depth():
    d, c, dd, v = cands((5.0, 0.9, 0.1, False), (4.0, 0.9, 0.1, False))
    D, C = fuse_candidates(d, c, dd, v)
    assert float(D) == 0 and float(C) == 0


def _plane_views(n=3, W=64, H=48):
    K = intrinsics(W, H)
    n_w = np.array([0.0, 0.0, 1.0])
    views = []
    for i in range(n):
        T = look_at([0.3 * i, 0.0, 0.0], [0.0, 0.0, 4.0])
        depth = plane_depth(K, T, H, W, n_w, 4.0).astype(np.float32)
        img = np.full((H, W, 3), 40 * i, np.uint8)
        views.append(dict(depth=depth, confidence=np.ones((H, W), np.float32), image=img, K=K, cam_from_world=T))
    return views


def test_multiview_consistency_keeps_agreeing_points_and_drops_outliers():
    views = _plane_views()
    views[0]["depth"][10:20, 10:20] *= 1.3  # an inconsistent blob in view 0
    cloud, masks = fuse_views(views, FusionOptions(min_num_views=2))
    assert not masks[0][10:20, 10:20].any()
    assert masks[0].mean() > 0.5
    # fused points lie on the plane z = 4
    assert np.abs(cloud.xyz[:, 2] - 4.0).max() < 1e-3
    # normals face the cameras (toward -z)
    assert (cloud.normal[:, 2] < -0.99).mean() > 0.95
    assert cloud.rgb.dtype == np.uint8 and len(cloud.confidence) == len(cloud)


def test_view_points_back_project_to_world():
    v = _plane_views(1)[0]
    pc = view_points(v["depth"], v["confidence"], v["image"], v["K"], v["cam_from_world"])
    assert len(pc) == v["depth"].size
    assert np.abs(pc.xyz[:, 2] - 4.0).max() < 1e-4
