import numpy as np
import torch

from dels_blender.core.geometry import epipolar_lines, relative_pose, project, backproject, scale_intrinsics
from .analytic import look_at, intrinsics


def random_pair(rng, W=64, H=48):
    c_ref = rng.normal(size=3)
    target = c_ref + np.array([0, 0, 5.0]) + rng.normal(size=3)
    c_src = c_ref + rng.normal(size=3) * rng.uniform(0.1, 2)
    Tr = look_at(c_ref, target)
    Ts = look_at(c_src, target + rng.normal(size=3) * 0.5)
    K = intrinsics(W, H, rng.uniform(0.5, 1.5) * W)
    rel = relative_pose(torch.tensor(Tr)[None], torch.tensor(Ts)[None])
    return torch.tensor(K)[None].float(), rel.float(), W, H


def test_depth_residual_round_trip_and_point():
    rng = np.random.default_rng(0)
    for _ in range(20):
        K, rel, W, H = random_pair(rng)
        L = epipolar_lines(K, K, rel, H, W, torch.tensor([5.0]))
        depth = torch.empty(1, H, W).uniform_(1.0, 20.0)
        # keep pixels whose point is in front of the source
        pts = backproject(depth, K)
        uv, z = project(pts, K, rel)
        ok = L.valid & (z > 0.1)
        E = L.depth_to_residual(depth)
        back = L.residual_to_depth(E)
        rel_err = ((back - depth).abs() / depth)[ok]
        assert ok.float().mean() > 0.5
        assert rel_err.max() < 1e-3
        # the point on the line is the projection of the 3-D point
        p = L.residual_to_point(E)
        assert (p - uv).norm(dim=1)[ok].max() < 1e-2


def test_direction_decreases_depth():
    rng = np.random.default_rng(1)
    for _ in range(20):
        K, rel, W, H = random_pair(rng)
        L = epipolar_lines(K, K, rel, H, W, torch.tensor([5.0]))
        d1 = L.residual_to_depth(torch.zeros(1, H, W))
        d2 = L.residual_to_depth(torch.full((1, H, W), 0.5))
        ok = L.valid & (d1 > 0) & (d2 > 0)
        # float32 cannot resolve the change where the point is almost on the source's focal plane
        assert (d2 <= d1)[ok].all()
        assert (d2 < d1)[ok].float().mean() > 0.99


def test_depth_interval_matches_finite_difference():
    rng = np.random.default_rng(2)
    K, rel, W, H = random_pair(rng)
    L = epipolar_lines(K, K, rel, H, W, torch.tensor([5.0]))
    E = torch.zeros(1, H, W)
    delta = torch.full((1, H, W), 1e-2)
    dD = L.depth_interval(E, delta)
    h = 1e-3
    deriv = (L.residual_to_depth(E - h) - L.residual_to_depth(E + h)) / (2 * h)
    ok = L.valid
    rel_err = ((dD - deriv.abs() * 1e-2).abs() / dD.clamp_min(1e-12))[ok]
    assert rel_err.median() < 1e-2


def test_scale_intrinsics_exact_for_pixel_centres():
    K = torch.tensor(intrinsics(64, 48)).float()
    K2 = scale_intrinsics(K, 0.5)
    X = torch.tensor([0.3, -0.2, 4.0])
    p = (K @ X)[:2] / X[2]
    p2 = (K2 @ X)[:2] / X[2]
    assert torch.allclose(p2, p * 0.5)


def test_points_behind_source_and_epipole_in_image_are_clamped():
    # source straight ahead of the reference: epipole inside the image, far points behind nothing
    Tr = look_at([0, 0, 0], [0, 0, 10])
    Ts = look_at([0, 0, 2.0], [0, 0, 12])  # 2 m forward along the axis
    K = torch.tensor(intrinsics(64, 48))[None].float()
    rel = relative_pose(torch.tensor(Tr)[None], torch.tensor(Ts)[None]).float()
    L = epipolar_lines(K, K, rel, 48, 64, torch.tensor([5.0]))
    # depths below 2 m are behind the source: residual clamping keeps depth > 2
    E = torch.full((1, 48, 64), 1e6)
    d = L.residual_to_depth(E)
    ok = L.valid
    assert ok.float().mean() > 0.9  # the centre pixel (ray through the source centre) is degenerate
    assert (d[ok] > 2.0 - 1e-3).all()
    E = torch.full((1, 48, 64), -1e6)
    d = L.residual_to_depth(E)
    assert torch.isfinite(d[ok]).all() and (d[ok] > 0).all()
