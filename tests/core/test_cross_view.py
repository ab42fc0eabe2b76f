"""The cross-view consensus: forward warping of depth maps, the per-pixel vote, and its place in the pipeline."""
import dataclasses

import numpy as np
import torch

from dels_blender.core.config import DelsConfig, FusionOptions, SearchOptions
from dels_blender.core.cross_view import CrossViewOptions, consensus, cross_view_consensus, warp_depth
from .analytic import intrinsics, look_at, plane_depth


def _plane_cameras(n=3, W=64, H=48):
    K = intrinsics(W, H)
    Ts = [look_at([0.4 * i - 0.4, 0.1 * i, 0.0], [0.0, 0.0, 4.0]) for i in range(n)]
    n_w, d_w = np.array([0.2, 0.0, 1.0]) / np.linalg.norm([0.2, 0.0, 1.0]), 4.0
    depths = [plane_depth(K, T, H, W, n_w, d_w).astype(np.float32) for T in Ts]
    return K, Ts, depths


def test_a_neighbours_plane_warps_onto_the_references_plane():
    K, (Ta, Tb, _), (da, db, _) = _plane_cameras()
    H, W = da.shape
    wd, wc = warp_depth(db, np.full_like(db, 0.7), K, Tb, K, Ta, (H, W))
    hit = wd > 0
    assert hit.mean() > 0.7
    # each point lands in the pixel that contains it, so it is off the pixel's centre by under a pixel's slope
    assert np.allclose(wd[hit], da[hit], rtol=5e-3)
    assert np.allclose(wc[hit], 0.7) and (wc[~hit] == 0).all()


def test_the_nearest_of_the_depths_landing_in_one_pixel_wins():
    """A view with the reference's pose and twice its focal length and size puts 2 x 2 of its pixels into each
    reference pixel: the nearest of the four is kept."""
    W, H = 8, 6
    K = intrinsics(W, H)
    K2 = K.copy()
    K2[:2] *= 2
    T = look_at([0, 0, 0], [0, 0, 1])
    d2 = np.full((2 * H, 2 * W), 5.0, np.float32)
    d2[1::2, ::2] = 3.0                         # one of each 2 x 2 block nearer
    wd, _ = warp_depth(d2, np.ones_like(d2), K2, T, K, T, (H, W))
    assert np.allclose(wd, 3.0)
    d2[1, 0] = 0.0                              # no depth there: the block's far ones are left
    wd, _ = warp_depth(d2, np.ones_like(d2), K2, T, K, T, (H, W))
    assert np.isclose(wd[0, 0], 5.0) and np.allclose(wd.ravel()[1:], 3.0)
    d2[:2, :2] = 0.0                            # nothing lands in the first pixel
    wd, _ = warp_depth(d2, np.ones_like(d2), K2, T, K, T, (H, W))
    assert wd[0, 0] == 0 and np.allclose(wd.ravel()[1:], 3.0)


def test_the_depth_most_maps_agree_on_wins_and_is_averaged():
    o = CrossViewOptions()
    # per pixel (columns): own depth and confidence, then three neighbours'
    own = np.array([[10.0, 10.0, 0.0, 10.0, 10.0, 0.0]], np.float32)
    own_c = np.array([[0.9, 0.5, 0.0, 0.05, 0.6, 0.0]], np.float32)
    nb = np.array([[[12.0, 10.05, 5.0, 11.0, 20.0, 7.0]], [[12.05, 13.0, 5.02, 11.0, 20.0, 0.0]],
                   [[0.0, 0.0, 0.0, 11.0, 0.0, 0.0]]], np.float32)
    nb_c = np.array([[[0.5, 0.5, 0.6, 0.05, 0.6, 0.9]], [[0.4, 0.9, 0.3, 0.05, 0.6, 0.0]],
                     [[0.0, 0.0, 0.0, 0.05, 0.0, 0.0]]], np.float32)
    d, c = consensus(own, own_c, nb, nb_c, o)
    # two neighbours that agree outvote a lone confident own depth; the result is their weighted log-mean
    assert np.isclose(d[0, 0], np.exp((0.5 * np.log(12.0) + 0.4 * np.log(12.05)) / 0.9), rtol=1e-5)
    assert np.isclose(c[0, 0], 0.5)
    # own depth backed by one neighbour beats a lone, more confident one; averaged with its backer
    assert np.isclose(d[0, 1], np.sqrt(10.0 * 10.05), rtol=1e-5) and np.isclose(c[0, 1], 0.5)
    # a pixel without its own depth takes the depth two neighbours agree on, with the larger confidence
    assert np.isclose(d[0, 2], np.exp((0.6 * np.log(5.0) + 0.3 * np.log(5.02)) / 0.9), rtol=1e-5)
    assert np.isclose(c[0, 2], 0.6)
    # below min_conf nothing counts: the pixel keeps what it had, for the β filter to drop
    assert d[0, 3] == 10.0 and np.isclose(c[0, 3], 0.05)
    # a tie keeps the reference's own depth: two agreeing neighbours against the own depth alone are no tie
    assert np.isclose(d[0, 4], 20.0, rtol=1e-5)
    one = consensus(own[:, 4:5], own_c[:, 4:5], nb[:1, :, 4:5], nb_c[:1, :, 4:5], CrossViewOptions(min_support=1))
    assert np.isclose(one[0][0, 0], 10.0) and np.isclose(one[1][0, 0], 0.6)
    # a lone neighbour's depth takes no part (min_support 2): the pixel keeps having none
    assert d[0, 5] == 0.0 and c[0, 5] == 0.0


def test_each_view_reads_the_maps_before_the_consensus_and_a_view_alone_keeps_its_map():
    K, Ts, depths = _plane_cameras()
    rng = np.random.default_rng(0)
    views = []
    for T, d in zip(Ts, depths):
        noisy = (d * np.exp(rng.normal(0, 0.02, d.shape))).astype(np.float32)
        views.append(dict(depth=noisy, confidence=rng.uniform(0.2, 1.0, d.shape).astype(np.float32), K=K,
                          cam_from_world=T))
    out = cross_view_consensus(views, [[1, 2], [0, 2], [0, 1]])
    # the same neighbours in the same order, the views listed the other way round
    back = cross_view_consensus(views[::-1], [[2, 1], [2, 0], [1, 0]])[::-1]
    for (d1, c1), (d2, c2) in zip(out, back):
        assert np.array_equal(d1, d2) and np.array_equal(c1, c2)
    # the last view reads the others' maps as they were, not their consensus
    last = cross_view_consensus(views, [[], [], [0, 1]])[2]
    assert np.array_equal(last[0], out[2][0]) and np.array_equal(last[1], out[2][1])
    # the vote of three noisy maps of one plane lies nearer the plane than a map alone
    err = lambda d, g: np.median(np.abs(np.log(d[g > 0] / g[g > 0])))  # noqa: E731
    assert err(out[0][0], depths[0]) < 0.9 * err(views[0]["depth"], depths[0])
    alone = cross_view_consensus(views, [[], [0], [0, 1]])
    assert alone[0][0] is views[0]["depth"] and alone[0][1] is views[0]["confidence"]


def test_pipeline_runs_the_consensus_over_the_references_before_the_beta_filter():
    """With every view a reference, FusionOptions(cross_view=True), the default, gives each view the consensus of the
    maps it has without it (its 4 neighbours: all the other views), then the β filter; one reference alone is left as
    it is."""
    from dels_blender.core.models import DelsNet
    from dels_blender.core.pipeline import reconstruct
    from training.evaluate import validation_scenes
    assert FusionOptions().cross_view
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet().eval()
    base = DelsConfig(num_sources=4, max_size=0, device="cpu", refs=scene.names(), threads=1,
                      search=SearchOptions(iterations=(1, 1, 2), second_search=False, multiview=False),
                      fusion=FusionOptions(beta=0.2, fuse_all=False))
    on = reconstruct(scene, base, model=net).views
    off_cfg = dataclasses.replace(base, fusion=dataclasses.replace(base.fusion, cross_view=False, beta=0.0))
    off = reconstruct(scene, off_cfg, model=net).views
    expect = cross_view_consensus([dict(depth=v.depth, confidence=v.confidence, K=v.K, cam_from_world=v.cam_from_world)
                                   for v in off], [[j for j in range(5) if j != i] for i in range(5)])
    for v, (d, c) in zip(on, expect):
        assert np.allclose(v.confidence, c) and np.allclose(v.depth, np.where(c >= 0.2, d, 0))
        assert len(v.points) == int((v.depth > 0).sum())
    assert any(not np.allclose(v.depth, np.where(o.confidence >= 0.2, o.depth, 0)) for v, o in zip(on, off))
    one = dataclasses.replace(base, refs=scene.names()[:1])
    alone = reconstruct(scene, one, model=net).views[0]
    alone_off = reconstruct(scene, dataclasses.replace(one, fusion=off_cfg.fusion), model=net).views[0]
    assert np.array_equal(alone.depth, np.where(alone_off.confidence >= 0.2, alone_off.depth, 0))
