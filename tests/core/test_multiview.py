"""The multi-view correlation: each source's ER-Net correlates its line samples with the reference in
every source, at the depths the samples stand for, and sees the mean (SearchOptions.multiview, our
addition; MODEL.md, Session 29)."""
import dataclasses
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dels_blender.core import pipeline
from dels_blender.core.config import DelsConfig, FusionOptions, SearchOptions
from dels_blender.core.estimate import ViewFeatures, estimate_depth, level_lines
from dels_blender.core.geometry import backproject, epipolar_lines, line_transfer, project, relative_pose
from dels_blender.core.models.ernet import LineLevel, line_steps
from training.evaluate import SAMPLE
from .analytic import intrinsics, look_at


def _cameras(rng, W=64, H=48, n=3):
    target = np.array([0, 0, 6.0])
    Tr = look_at([0, 0, 0], target)
    K = torch.tensor(intrinsics(W, H, 0.9 * W))[None].float()
    rels = [relative_pose(torch.tensor(Tr)[None], torch.tensor(look_at(rng.normal(size=3) * 0.8, target))[None]).float()
            for _ in range(n)]
    return K, rels


def _two_sources(rng, W, H):
    """Two random sources' cameras around the reference and the reference's lines in each, from 6 m."""
    K, (ra, rb) = _cameras(rng, W, H, 2)
    return K, (ra, rb), epipolar_lines(K, K, ra, H, W, torch.tensor([6.0])), epipolar_lines(K, K, rb, H, W, torch.tensor([6.0]))


def test_the_line_transfer_puts_each_sample_where_the_other_source_sees_it():
    """line_transfer(Lj, Lk).grid(E) is, in grid_sample's coordinates of source k, the projection of the point
    at residual E on source j's line; into source j itself it is the line's own point. Points behind a
    source are masked; residuals off the line take its end's point."""
    rng = np.random.default_rng(4)
    W, H = 64, 48
    for trial in range(6):
        K, (ra, rb), La, Lb = _two_sources(rng, W, H)
        depth = torch.empty(1, H, W, 5).uniform_(3.0, 12.0)
        E = torch.stack([La.depth_to_residual(depth[..., i]) for i in range(5)], -1)
        to_px = lambda g: (g + 1.0) * 0.5 * torch.tensor([W, H], dtype=g.dtype)   # noqa: E731
        own, own_ok = line_transfer(La, La, (H, W)).grid(E)
        line = La.residual_to_point(E[..., 2])
        m = (own_ok[..., 2] > 0)
        assert m.float().mean() > 0.3
        assert (to_px(own[..., 2, :]) - line.permute(0, 2, 3, 1)).norm(dim=-1)[m].max() < 1e-2
        g, ok = line_transfer(La, Lb, (H, W)).grid(E)
        for i in range(5):
            uv, z = project(backproject(depth[..., i], K), K, rb)
            _, za = project(backproject(depth[..., i], K), K, ra)
            uv = uv.permute(0, 2, 3, 1)
            seen = La.valid & Lb.valid & (z > 0.1) & (za > 0.1) & (uv[..., 0] > 0.5) & (uv[..., 0] < W - 0.5) \
                & (uv[..., 1] > 0.5) & (uv[..., 1] < H - 0.5)
            assert (ok[..., i] > 0)[seen].all() and seen.float().mean() > 0.2
            assert (to_px(g[..., i, :]) - uv).norm(dim=-1)[seen].max() < 1e-2
        # off the line: the point of the line's end (clamped, as the search's residuals are)
        tb = line_transfer(La, Lb, (H, W))
        ends = torch.stack([La.E_lo - 5.0, La.E_lo + 1e-3, La.E_hi + 5.0, La.E_hi - 1e-3], -1)
        ge, oke = tb.grid(torch.where(torch.isfinite(ends), ends, torch.zeros_like(ends)))
        fin = torch.isfinite(La.E_lo) & (oke[..., 0] > 0)
        assert fin.any() and torch.allclose(ge[..., 0, :][fin], ge[..., 1, :][fin], atol=1e-4)
        # a source turned round, 2 m behind the reference's centre along its axis, sees the points at 6 m behind it
        turned = torch.tensor([[-1.0, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, -1, 2.0], [0, 0, 0, 1]])[None]
        Lt = epipolar_lines(K, K, turned, H, W, torch.tensor([1.0]))
        six = La.depth_to_residual(torch.full((1, H, W), 6.0)).unsqueeze(-1)
        assert Lt.valid.any() and line_transfer(La, Lt, (H, W)).grid(six)[1].sum() == 0


def test_the_pooled_transfer_is_the_mean_of_its_four_pixels_transfers():
    """LineTransfer.pooled() at the 2x2-pooled residual lands where the four pixels' own transfers land on
    average (to well under a pixel of source k; ceil pooling, so odd sizes too)."""
    rng = np.random.default_rng(7)
    W, H = 63, 47
    for trial in range(4):
        K, (ra, rb), La, Lb = _two_sources(rng, W, H)
        t = line_transfer(La, Lb, (H, W))
        # a smooth surface: a slanted plane's depths, as residuals on a's lines, and 25 samples 1 px apart
        yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
        E = La.clamp_residual(La.depth_to_residual((5.0 + 0.02 * xx + 0.01 * yy)[None]))
        steps = line_steps()
        g, ok = t.grid(E.unsqueeze(-1) + 2 * steps)
        n = steps.numel()
        mean = F.avg_pool2d(g.view(1, H, W, 2 * n).permute(0, 3, 1, 2), 2, ceil_mode=True).permute(0, 2, 3, 1)
        all_ok = -F.max_pool2d(-ok.permute(0, 3, 1, 2), 2, ceil_mode=True).permute(0, 2, 3, 1) > 0
        p = t.pooled()
        assert p.ax.shape == (1, (H + 1) // 2, (W + 1) // 2)
        Ep = F.avg_pool2d(E.unsqueeze(1), 2, ceil_mode=True)[:, 0]
        gp, okp = p.grid(Ep.unsqueeze(-1) + 2 * steps)
        both = all_ok & (okp > 0)
        assert both.float().mean() > 0.3
        err = ((gp.view(*gp.shape[:3], -1) - mean) * 0.5 * torch.tensor([W, H] * n)).view(*gp.shape).norm(dim=-1)
        e = err[both]   # second order: where E varies within the block, the map's curvature over ±12 px
        assert e.median() < 0.01 and e.max() < 0.5, (e.median(), e.max())


def test_the_er_net_averages_its_lower_scales_correlation_too():
    """ERNet.forward(lower=...): a copy of the source's own features at its own pooled line's points changes
    nothing at any scale; other features there change the logits."""
    from dels_blender.core.models.ernet import ERNet
    torch.manual_seed(5)
    net = ERNet(8).eval()
    ref, center, direction, delta, _ = _line_inputs(H=16, W=12)
    src = torch.nn.functional.normalize(torch.randn(1, 8, 14, 18), dim=1)
    rp, sp = ERNet.pyramid(ref), ERNet.pyramid(src)
    other = ERNet.pyramid(torch.randn(1, 8, 14, 18))
    scales, c, d, dl = [], center, direction, delta
    for sc in (1, 2):
        c, d, dl = ERNet._down_line(c, d, dl)
        Hs, Ws = sp[sc].shape[-2:]
        pts = (c.permute(0, 2, 3, 1).unsqueeze(3)
               + d.permute(0, 2, 3, 1).unsqueeze(3) * (dl.unsqueeze(-1) * line_steps()).unsqueeze(-1))
        grid = pts * torch.tensor([2.0 / Ws, 2.0 / Hs]) - 1.0   # as sample_along_line normalises
        inside = ((grid.abs() < 1.0).all(-1)).float()
        scales.append((grid.contiguous(), inside))
    with torch.no_grad():
        base = net(rp, sp, center, direction, delta)
        same = net(rp, sp, center, direction, delta, lower=[[(sp[s + 1], g, m)] for s, (g, m) in enumerate(scales)])
        diff = net(rp, sp, center, direction, delta, lower=[[(other[s + 1], g, m)] for s, (g, m) in enumerate(scales)])
    assert torch.allclose(same, base, atol=1e-4), (same - base).abs().max()
    assert not torch.allclose(diff, base, atol=1e-3)


def _line_inputs(seed=3, H=12, W=10):
    torch.manual_seed(seed)
    ref = torch.nn.functional.normalize(torch.randn(1, 8, H, W), dim=1)
    # every sample inside the 18 x 14 source (outside, the pair's bilinear border samples count, the mean's do not)
    center = torch.tensor([6.0, 5.5]).view(1, 2, 1, 1) + torch.rand(1, 2, H, W) * torch.tensor([6.0, 3.0]).view(1, 2, 1, 1)
    ang = torch.rand(1, H, W) * 6.3
    direction = torch.stack([ang.cos(), ang.sin()], 1)
    delta = torch.rand(1, H, W) * 0.4 + 0.1
    points = (center.permute(0, 2, 3, 1).unsqueeze(3)
              + direction.permute(0, 2, 3, 1).unsqueeze(3) * (delta.unsqueeze(-1) * line_steps()).unsqueeze(-1))
    grid = points * torch.tensor([2.0 / 18, 2.0 / 14]) - 1.0   # the 18 x 14 source's normalised coordinates
    return ref, center, direction, delta, grid


def test_the_line_level_averages_the_correlation_over_the_sources():
    """With the other source's samples at the same points: a copy of the same features changes nothing, and
    other features give the mean of the two pairs' correlation profiles where both samples are in the images
    (and the pair's own where only it sees the sample); the deformable response stays the pair's."""
    level = LineLevel(8, 4, 16)
    ref, center, direction, delta, grid = _line_inputs()
    src = torch.randn(1, 8, 14, 18)
    other = torch.randn(1, 8, 14, 18)
    ok = torch.ones(grid.shape[:-1])
    with torch.no_grad():
        y, prof = level(ref, src, center, direction, delta)
        y_same, prof_same = level(ref, src, center, direction, delta, others=[(src, grid, ok)])
        _, prof_other = level(ref, other, center, direction, delta)
        y_mv, prof_mv = level(ref, src, center, direction, delta, others=[(other, grid, ok)])
        half = ok.clone()
        half[..., :12] = 0.0   # the other source does not see the first 12 samples
        _, prof_half = level(ref, src, center, direction, delta, others=[(other, grid, half)])
    assert torch.allclose(y_same, y, atol=1e-5) and torch.allclose(prof_same, prof, atol=1e-5)
    assert torch.allclose(prof_mv, 0.5 * (prof + prof_other), atol=1e-5)
    assert not torch.allclose(y_mv, y, atol=1e-3)
    assert torch.allclose(prof_half[..., :12], prof[..., :12], atol=1e-5)
    assert torch.allclose(prof_half[..., 12:], prof_mv[..., 12:], atol=1e-5)


def test_the_pipeline_adds_each_source_s_multi_view_candidate_to_its_pair_s_where_the_options_say_so(monkeypatch):
    """The first round searches each source alone, then each with the 2 others' correlation; both candidates go
    into the fusion, each against the source's one second search (from the first map, the pair alone)."""
    from dels_blender.core.models import DelsNet
    from training.evaluate import validation_scenes
    scene, gts = next(validation_scenes(1, 64, 48))
    torch.manual_seed(0)
    net = DelsNet().eval()
    cfg = DelsConfig(num_sources=3, max_size=0, device="cpu", refs=list(gts), threads=1, refine_cameras="off",
                     search=SearchOptions(iterations=(1, 1, 1)),
                     fusion=FusionOptions(beta=0.0, fuse_all=False, propagate=False, plane_fill=False, smooth=False,
                                          edge_select=False))
    seen, ticks = [], []
    real = pipeline.estimate_depth

    def spy(net_, ref, src, lines, opts, **kw):
        others = kw.get("others")
        seen.append((kw.get("again", False),
                     None if others is None else [o[1] is not lines and o[0] is not src for o in others]))
        return real(net_, ref, src, lines, opts, **kw)

    monkeypatch.setattr(pipeline, "estimate_depth", spy)
    on = pipeline.reconstruct(scene, cfg, model=net, keep_candidates=True, progress=lambda f, m: ticks.append(f))
    assert seen == [(False, None)] * 3 + [(False, [True, True])] * 3 + [(True, None)] * 3
    assert len(ticks) == 9 * sum(cfg.search.iterations) and ticks[-1] == 1.0
    cands = on.views[0].candidates
    assert len(cands) == 6 and [c["source"] for c in cands[3:]] == [c["source"] for c in cands[:3]]
    seen.clear()
    off = pipeline.reconstruct(scene, dataclasses.replace(cfg, search=dataclasses.replace(cfg.search, multiview=False)),
                               model=net, keep_candidates=True)
    assert seen == [(False, None)] * 3 + [(True, None)] * 3 and len(off.views[0].candidates) == 3
    assert not np.array_equal(on.views[0].depth, off.views[0].depth)


@pytest.mark.skipif(not os.path.isdir(SAMPLE), reason="sample scene missing")
def test_the_shipped_weights_match_more_pixels_with_the_multiview_correlation():
    """The bundled sample, its first view at 320 px against 4 sources, each source's own search (before the
    fusion): with the correlation averaged over the sources more pixels are within 2 % of the truth."""
    from dels_blender.core.initial_depth import initial_depth
    from dels_blender.core.io.images import prepare_view
    from dels_blender.core.view_selection import select_sources
    from dels_blender.core.weights_io import load_weights
    from training.evaluate import gt_at, load_folder
    scene, gts = load_folder(SAMPLE)
    net = load_weights(None, "cpu").eval()
    r = sorted(gts)[0]
    srcs = select_sources(scene, r, 4)
    views = {n: prepare_view(scene.view(n), 320) for n in [r] + srcs}
    gt = gt_at(gts[r], (views[r].height, views[r].width))
    mat = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]   # noqa: E731
    start = torch.tensor([initial_depth(scene.view(r), scene, None)], dtype=torch.float64)
    with torch.no_grad():
        feats = {n: ViewFeatures.compute(net, pipeline.image_tensor(v, "cpu")) for n, v in views.items()}
        lines = [level_lines(mat(views[r].K), mat(views[s].K), mat(views[r].cam_from_world), mat(views[s].cam_from_world),
                             (views[r].height, views[r].width), start) for s in srcs]
        share = {}
        for mv in (False, True):
            within = []
            for j, s in enumerate(srcs):
                others = [(feats[o], lines[k]) for k, o in enumerate(srcs) if k != j] if mv else None
                res, _ = estimate_depth(net, feats[r], feats[s], lines[j], SearchOptions(), others=others)
                err = np.abs(res.depth[0].double().numpy() - gt) / np.maximum(gt, 1e-9)
                within.append(((err < 0.02) & (gt > 0)).sum() / (gt > 0).sum())
            share[mv] = float(np.mean(within))
    assert share[True] > share[False] + 0.03, share
