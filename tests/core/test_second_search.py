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
                     search=SearchOptions(iterations=(1, 1, 2), second_search=False),
                     fusion=FusionOptions(beta=0.0, fuse_all=False, propagate=False, plane_fill=False))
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
