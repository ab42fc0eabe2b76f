"""Plane smoothing: noisy depths on a plane move to the plane, an edge between two surfaces stays, exact and missing
depths stay, and the result does not depend on the depth's scale."""
import numpy as np
import torch

from dels_blender.core.plane_smoothing import PlaneSmoothingOptions, smooth_planes
from .analytic import intrinsics, look_at, plane_depth

H, W = 120, 160
# the default window (radius 24 px, every 6 px) at this size; by default it is for 640 px images and scales with the size
OPTS = PlaneSmoothingOptions(at_size=W)


def slanted_plane(offset=0.5):
    K = intrinsics(W, H)
    T = look_at([0.3, -0.5, -4.0], [0.0, 0.0, 0.0])
    return plane_depth(K, T, H, W, np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0]), offset)


def rel_error(depth, truth):
    return np.abs(depth / truth - 1)


def test_noisy_depths_on_a_slanted_plane_move_to_it():
    rng = np.random.default_rng(0)
    truth = slanted_plane()
    assert truth.min() > 0 and truth.max() / truth.min() > 1.2  # slanted, seen whole
    noisy = (truth * np.exp(rng.normal(0, 0.01, truth.shape))).astype(np.float32)
    out = smooth_planes(torch.from_numpy(noisy), torch.ones(H, W), OPTS).numpy()
    before, after = rel_error(noisy, truth), rel_error(out, truth)
    inner = (slice(24, -24), slice(24, -24))  # whole windows: the fit there is not one-sided
    # 1 % noise per pixel (0.67 % median); the 81 samples of a window average it to under 0.1 %, slope and all
    assert np.median(before[inner]) > 0.006
    assert np.median(after[inner]) < 0.0012 and np.mean(after[inner] < 0.01) > 0.99 > 0.75 > np.mean(before[inner] < 0.01)


def test_an_exact_plane_stays_and_missing_depths_stay_missing():
    truth = slanted_plane().astype(np.float32)
    truth[40:60, 50:90] = 0  # a hole: no depth there
    out = smooth_planes(torch.from_numpy(truth), opts=OPTS).numpy()
    assert (out[40:60, 50:90] == 0).all()
    on = truth > 0
    # the slopes' small ridge moves one-sided fits in the corners by a few 1e-4 at most
    assert np.median(rel_error(out[on], truth[on])) < 1e-4 and rel_error(out[on], truth[on]).max() < 1e-3


def test_an_edge_between_two_surfaces_stays_sharp():
    """A box face at 80 % of the background's depth beside the background: each side keeps its own plane up to
    the edge, since only depths within 5 % of a pixel's own enter its fit."""
    rng = np.random.default_rng(1)
    back = slanted_plane()
    front = 0.8 * slanted_plane()
    truth = np.where(np.arange(W)[None, :] < W // 2, front, back).astype(np.float32)
    noisy = (truth * np.exp(rng.normal(0, 0.005, truth.shape))).astype(np.float32)
    out = smooth_planes(torch.from_numpy(noisy), opts=OPTS).numpy()
    near_edge = (slice(20, -20), slice(W // 2 - 3, W // 2 + 3))
    assert rel_error(out[near_edge], truth[near_edge]).max() < 0.02


def test_a_lone_wrong_depth_is_left_alone_and_confidence_weighs_the_fit():
    """A depth with no neighbour near it has nothing to fit and keeps its value (the fill and the β filter judge it);
    doubted depths within the tolerance count less than confident ones."""
    truth = slanted_plane().astype(np.float32)
    depth = truth.copy()
    depth[60, 80] *= 1.5
    out = smooth_planes(torch.from_numpy(depth), opts=OPTS).numpy()
    assert out[60, 80] == depth[60, 80]
    # a patch 3 % too far: confident, it stays near its own depth; doubted among confident truth, it moves to the plane
    patch = (slice(50, 70), slice(70, 90))
    depth = truth.copy()
    depth[patch] *= 1.03
    conf = np.ones((H, W), np.float32)
    kept = smooth_planes(torch.from_numpy(depth), torch.from_numpy(conf), OPTS).numpy()
    conf[patch] = 0.05
    moved = smooth_planes(torch.from_numpy(depth), torch.from_numpy(conf), OPTS).numpy()
    centre = (slice(57, 63), slice(77, 83))
    assert rel_error(moved[centre], truth[centre]).max() < 0.5 * rel_error(kept[centre], truth[centre]).min()


def test_the_result_scales_with_the_depth():
    """No depth range anywhere: the same scene 1000 times farther smooths to 1000 times the depths."""
    rng = np.random.default_rng(2)
    noisy = (slanted_plane() * np.exp(rng.normal(0, 0.02, (H, W)))).astype(np.float32)
    conf = torch.from_numpy(rng.uniform(0, 1, (H, W)).astype(np.float32))
    near = smooth_planes(torch.from_numpy(noisy), conf, OPTS).numpy()
    far = smooth_planes(torch.from_numpy(noisy * 1000), conf, OPTS).numpy()
    # up to float32 rounding, which can move a sample across a tolerance's border
    diff = np.abs(far / (1000 * near) - 1)
    assert np.mean(diff < 1e-5) > 0.995 and diff.max() < 0.01


def test_options_narrow_the_window():
    """A window of 5 × 5 samples averages fewer than the default's 9 × 9: less noise removed."""
    rng = np.random.default_rng(3)
    truth = slanted_plane()
    noisy = torch.from_numpy((truth * np.exp(rng.normal(0, 0.01, truth.shape))).astype(np.float32))
    wide = rel_error(smooth_planes(noisy, opts=OPTS).numpy(), truth)[24:-24, 24:-24]
    narrow = rel_error(smooth_planes(noisy, opts=PlaneSmoothingOptions(radius=8, step=4, at_size=W)).numpy(), truth)[24:-24, 24:-24]
    assert np.median(wide) < 0.7 * np.median(narrow)


def test_the_window_scales_down_with_the_image_size():
    """The default window is for 640 px images: at 320 px it has half the radius and step, so the same scene
    at twice the resolution (each pixel repeated 2 × 2) smooths to the same depths at the same places; above
    640 px it stays 24 px."""
    rng = np.random.default_rng(4)
    small = (slanted_plane() * np.exp(rng.normal(0, 0.01, (H, W)))).astype(np.float32)
    conf = rng.uniform(0, 1, (H, W)).astype(np.float32)
    big = np.repeat(np.repeat(small, 2, 0), 2, 1)
    big_conf = np.repeat(np.repeat(conf, 2, 0), 2, 1)
    at_320 = PlaneSmoothingOptions(at_size=2 * W)  # so that the small map (160 px) gets radius 12 and step 3
    out_small = smooth_planes(torch.from_numpy(small), torch.from_numpy(conf), at_320).numpy()
    out_big = smooth_planes(torch.from_numpy(big), torch.from_numpy(big_conf), at_320).numpy()
    diff = np.abs(out_big[::2, ::2] / out_small - 1)
    assert np.mean(diff < 1e-5) > 0.995 and diff.max() < 0.01
    assert np.abs(out_small / small - 1).mean() > 1e-3  # it did smooth
    # larger than at_size: the window stays as it is, so the big map smooths as with at_size = its own size
    same = smooth_planes(torch.from_numpy(big), torch.from_numpy(big_conf), PlaneSmoothingOptions(at_size=W)).numpy()
    assert np.array_equal(same, smooth_planes(torch.from_numpy(big), torch.from_numpy(big_conf),
                                              PlaneSmoothingOptions(at_size=2 * W)).numpy())
