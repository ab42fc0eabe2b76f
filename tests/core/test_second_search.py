"""The second search: each source searched again from the first round's depth map, each pixel keeping
its more confident estimate (SearchOptions.second_search, our addition; MODEL.md, Session 25)."""
import dataclasses

import numpy as np
import torch

from dels_blender.core import pipeline
from dels_blender.core.config import DelsConfig, FusionOptions, SearchOptions
from dels_blender.core.estimate import level_lines
from dels_blender.core.geometry import relative_pose
from .analytic import intrinsics, look_at


def _pair(W=64, H=48):
    K = torch.tensor(intrinsics(W, H, 0.9 * W))[None]
    Tr = torch.tensor(look_at([0, 0, 0], [0, 0, 5.0]))[None]
    Ts = torch.tensor(look_at([0.6, 0.1, 0], [0, 0, 5.0]))[None]
    return K, Tr, Ts, (H, W)


def test_a_per_pixel_start_gives_each_pixel_its_own_line_origin():
    K, Tr, Ts, (H, W) = _pair()
    const = level_lines(K, K, Tr, Ts, (H, W), torch.tensor([4.0], dtype=torch.float64))
    flat = level_lines(K, K, Tr, Ts, (H, W), torch.full((1, H, W), 4.0, dtype=torch.float64))
    for a, b in zip(const, flat):   # a constant map is the constant start, at every level
        for f in ("A", "dir", "p0", "d0", "E_lo", "E_hi", "valid"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
    ramp = torch.linspace(2.0, 9.0, W, dtype=torch.float64).expand(1, H, W).contiguous()
    lines = level_lines(K, K, Tr, Ts, (H, W), ramp)
    assert torch.allclose(lines[0].d0.double(), ramp, rtol=1e-6)
    for j in (1, 2):   # the coarser levels start at the map's depths, nearest, at their own size
        d = lines[j].d0[0]
        assert d.shape == (H >> j, W >> j)
        assert torch.allclose(d[0].double(), ramp[0, 0, :: 2 ** j], rtol=1e-6)


def test_the_second_search_starts_at_the_first_depth_map_and_keeps_the_more_confident_estimate(monkeypatch):
    from dels_blender.core.models import DelsNet
    from training.evaluate import validation_scenes
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet().eval()
    one = DelsConfig(num_sources=2, max_size=0, device="cpu", refs=list(gts), threads=1, refine_cameras="off",
                     search=SearchOptions(iterations=(1, 1, 2), second_search=False, multiview=False),
                     # no depth-edge selection: it runs in the last round only, so a one-round job's map has it and
                     # the first round of two does not
                     fusion=FusionOptions(beta=0.0, fuse_all=False, propagate=False, plane_fill=False, edge_select=False))
    first = pipeline.reconstruct(scene, one, model=net, keep_candidates=True)
    starts, ticks = [], []
    real = pipeline.level_lines
    monkeypatch.setattr(pipeline, "level_lines", lambda *a: starts.append(a[-1].clone()) or real(*a))
    two = dataclasses.replace(one, search=dataclasses.replace(one.search, second_search=True))
    both = pipeline.reconstruct(scene, two, model=net, keep_candidates=True, progress=lambda f, m: ticks.append(f))
    d0 = first.summary["initial_depth"][one.refs[0]]
    # two sources from the constant start, then the same two from the first round's map (d0 where it has none)
    assert [s.shape for s in starts] == [(1,), (1,), (1, 72, 96), (1, 72, 96)]
    expect = np.where(first.views[0].depth > 0, first.views[0].depth, d0)
    assert np.allclose(starts[2][0].numpy(), expect) and torch.equal(starts[2], starts[3])
    # the progress counts both searches' iterations
    assert len(ticks) == 2 * 2 * sum(one.search.iterations) and ticks[-1] == 1.0
    changed = 0
    for a, b in zip(first.views[0].candidates, both.views[0].candidates):
        assert (b["confidence"] >= a["confidence"]).all()
        moved = b["confidence"] > a["confidence"]
        changed += int(moved.sum())
        # a pixel that took the second estimate took all of it: its depth and ΔD with its confidence
        assert not np.array_equal(b["depth"][moved], a["depth"][moved])
    assert changed > 0


def test_the_second_search_uses_its_own_nets_where_the_file_has_them():
    """Architecture v8: DelsNet.search_nets(again=True) are the second search's ER-Nets and C-Net;
    grown as copies they compute what the first search's do, and once changed only the second
    search changes (the first round stays the shipped one)."""
    from dels_blender.core.estimate import ViewFeatures, estimate_depth
    from dels_blender.core.models import DelsNet
    from training.train import grow_second_search
    torch.manual_seed(0)
    net = DelsNet().eval()
    assert net.search_nets(True) == (net.ernets, net.cnet)   # a file without them: the first's
    grown = grow_second_search(net).eval()
    assert grown.cfg.second_search_nets and grown.cfg.version == 8
    assert grown.search_nets(True) == (grown.ernets_again, grown.cnet_again)
    K, Tr, Ts, (H, W) = _pair()
    torch.manual_seed(1)
    ref_img, src_img = torch.rand(1, 3, H, W), torch.rand(1, 3, H, W)
    opts = SearchOptions(iterations=(1, 1, 2))
    start = torch.full((1, H, W), 5.0, dtype=torch.float64)

    def run(model, again):
        with torch.no_grad():
            ref, src = ViewFeatures.compute(model, ref_img), ViewFeatures.compute(model, src_img)
            res, conf = estimate_depth(model, ref, src, level_lines(K, K, Tr, Ts, (H, W), start), opts, again=again)
        return res.depth, conf
    base = run(net, False)
    assert all(torch.equal(a, b) for a, b in zip(run(net, True), base))   # no nets of its own: the first search
    assert all(torch.equal(a, b) for a, b in zip(run(grown, False), base))
    # grown as copies, the second search is the first's nets on centred partitions (they train on those)
    centred = run(grown, True)
    from dels_blender.core.estimate import network_classifier
    from dels_blender.core.search import dels_search
    with torch.no_grad():
        ref, src = ViewFeatures.compute(net, ref_img), ViewFeatures.compute(net, src_img)
        expect = dels_search(network_classifier(net, ref, src), level_lines(K, K, Tr, Ts, (H, W), start), opts,
                             centred=True)
    assert torch.equal(centred[0], expect.depth) and not torch.equal(centred[0], base[0])
    with torch.no_grad():
        for p in [*grown.ernets_again.parameters(), *grown.cnet_again.parameters()]:
            p.add_(0.05 * torch.randn_like(p))
    d, c = run(grown, False)
    assert torch.equal(d, base[0]) and torch.equal(c, base[1])
    d, c = run(grown, True)
    assert not torch.equal(d, centred[0]) and not torch.equal(c, centred[1])


def test_the_pipeline_s_first_round_stays_the_first_search_s_with_nets_of_the_second_s_own():
    """With the second search's own nets changed, a one-search reconstruction is unchanged and the
    default one differs; grown as copies, the one-search reconstruction is the ungrown file's."""
    from dels_blender.core.models import DelsNet
    from training.evaluate import validation_scenes
    from training.train import grow_second_search
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet().eval()
    grown = grow_second_search(net).eval()
    two = DelsConfig(num_sources=2, max_size=0, device="cpu", refs=list(gts), threads=1, refine_cameras="off",
                     search=SearchOptions(iterations=(1, 1, 2)),
                     fusion=FusionOptions(beta=0.0, fuse_all=False, propagate=False, plane_fill=False))
    one = dataclasses.replace(two, search=dataclasses.replace(two.search, second_search=False, multiview=False))
    depth = lambda model, cfg: pipeline.reconstruct(scene, cfg, model=model).views[0].depth  # noqa: E731
    base = depth(net, one)
    assert np.array_equal(depth(grown, one), base)
    copied = depth(grown, two)
    with torch.no_grad():
        for p in grown.ernets_again.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert np.array_equal(depth(grown, one), base)
    assert not np.array_equal(depth(grown, two), copied)
