"""Networks: shapes, gradients, CPU/CUDA parity, weights I/O."""
import pytest
import torch

from dels_blender.core.config import SearchOptions
from dels_blender.core.errors import DelsError
from dels_blender.core.estimate import ViewFeatures, estimate_depth, level_lines
from dels_blender.core.models import ARCH_VERSION, DelsNet, ModelConfig
from dels_blender.core.models.ernet import sample_along_line
from dels_blender.core.weights_io import load_weights, save_weights
from .analytic import intrinsics, look_at


def _pair(W=64, H=48):
    K = torch.tensor(intrinsics(W, H))[None]
    Tr = torch.tensor(look_at([0, 0, 0], [0, 0, 4]))[None]
    Ts = torch.tensor(look_at([0.4, 0, 0], [0, 0, 4]))[None]
    return K, Tr, Ts


def _run(net, device="cpu", W=64, H=48, record=False, opts=None):
    torch.manual_seed(1)
    img = torch.rand(2, 3, H, W, device=device)
    K, Tr, Ts = (x.to(device) for x in _pair(W, H))
    ref, src = ViewFeatures.compute(net, img).split(1)
    lines = level_lines(K, K, Tr, Ts, (H, W), torch.tensor([4.0], dtype=torch.float64, device=device))
    return estimate_depth(net, ref, src, lines, opts or SearchOptions(), record=record)


def test_shapes():
    net = DelsNet().eval()
    with torch.no_grad():
        f = net.fpn(torch.rand(1, 3, 48, 64))
    assert [tuple(x.shape) for x in f] == [(1, 8, 48, 64), (1, 16, 24, 32), (1, 32, 12, 16)]
    with torch.no_grad():
        res, conf = _run(net)
    assert res.depth.shape == (1, 48, 64) and conf.shape == (1, 48, 64)
    assert ((conf >= 0) & (conf <= 1)).all()
    assert res.entropy.shape == (1, 48, 64)


def test_sampling_along_line_hits_the_right_pixels():
    feat = torch.arange(16 * 16, dtype=torch.float32).view(1, 1, 16, 16)
    center = torch.tensor([[[[8.5]], [[4.5]]]])  # pixel (8, 4) centre
    direction = torch.tensor([[[[1.0]], [[0.0]]]])
    s, inb = sample_along_line(feat, center, direction, torch.tensor([[[2.0]]]))
    # δ = 2: samples one pixel apart, sample 12 at the centre; layout [N, C, P, n]
    vals = s[0, 0, 0]
    assert vals[12] == 4 * 16 + 8 and vals[13] == 4 * 16 + 9 and vals[11] == 4 * 16 + 7
    # x = 8.5 + (i - 12) lies in the 16-px image for i = 4..19 only
    assert inb[0, 0, 0].tolist() == [0.0] * 4 + [1.0] * 16 + [0.0] * 5


def _line_level_reference(level, ref, src, center, direction, delta):
    """LineLevel as its docstring defines it: 1x1 convolutions over the channel-first samples
    [C*n], the group correlations [G*n] and the mask [n], each sample taken by its own
    grid_sample at centre + (i - 12) δ/2 along the direction."""
    B, C, Hs, Ws = src.shape
    G = level.groups
    samples, masks = [], []
    for i in range(25):
        p = center + direction * (delta.unsqueeze(1) * (i - 12) * 0.5)
        g = torch.stack([p[:, 0] * 2 / Ws - 1, p[:, 1] * 2 / Hs - 1], -1)
        masks.append(((g.abs() < 1).all(-1)).float())
        samples.append(torch.nn.functional.grid_sample(src, g, align_corners=False))
    s = torch.stack(samples, 2)                                    # [B, C, n, H, W]
    corr = (ref.unsqueeze(2) * s).view(B, G, C // G, 25, *s.shape[-2:]).sum(2)   # [B, G, n, H, W]
    x_def = s.reshape(B, C * 25, *s.shape[-2:])
    x_cor = corr.reshape(B, G * 25, *s.shape[-2:])
    y = level.deform(x_def) + level.corr(x_cor) + level.mask(torch.stack(masks, 1))
    return y, corr.sum(1)


@pytest.mark.parametrize("batch,threads", [(1, 1), (1, 2), (2, 2), (1, 3)])
def test_line_level_equals_its_convolution_form(batch, threads):
    """The fast layout (grid_sample's own output order, per-channel matrix products, rows cut
    over the threads) computes exactly the 1x1 convolutions over concatenated samples."""
    from dels_blender.core.models.ernet import LineLevel
    torch.manual_seed(3)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        level = LineLevel(8, 4, 16)
        H, W = 12, 10
        ref = torch.nn.functional.normalize(torch.randn(batch, 8, H, W), dim=1)
        src = torch.randn(batch, 8, 14, 18).contiguous(memory_format=torch.channels_last)
        center = torch.rand(batch, 2, H, W) * torch.tensor([18.0, 14.0]).view(1, 2, 1, 1)
        ang = torch.rand(batch, H, W) * 6.3
        direction = torch.stack([ang.cos(), ang.sin()], 1)
        delta = torch.rand(batch, H, W) * 3 + 0.5
        with torch.no_grad():
            y, profile = level(ref, src, center, direction, delta)
            y_ref, profile_ref = _line_level_reference(level, ref, src, center, direction, delta)
        assert torch.allclose(y, y_ref, atol=1e-5), (y - y_ref).abs().max()
        assert torch.allclose(profile, profile_ref.permute(0, 2, 3, 1), atol=1e-5)
        # and the same gradients (training runs the fast form too)
        src.requires_grad_(True)
        probe = torch.randn(y.shape)
        grads = []
        for fn in (level, lambda *a: _line_level_reference(level, *a)):
            level.zero_grad()
            src.grad = None
            out, prof = fn(ref, src, center, direction, delta)
            prof = prof if prof.shape[-1] == 25 else prof.permute(0, 2, 3, 1)
            ((out * probe).sum() + prof.square().sum()).backward()
            grads.append([src.grad.clone()] + [p.grad.clone() for p in level.parameters()])
        for g, g_ref in zip(*grads):
            assert torch.allclose(g, g_ref, atol=1e-4), (g - g_ref).abs().max()
    finally:
        torch.set_num_threads(old)


def test_gradients_reach_every_trained_part():
    net = DelsNet().train()
    res, conf = _run(net, record=True)
    loss = sum(r.logits.logsumexp(1).mean() for r in res.records) + conf.mean()
    loss.backward()
    for name in ("fpn", "ernets.0", "ernets.1", "ernets.2", "cnet"):
        grads = [p.grad for n, p in net.named_parameters() if n.startswith(name)]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    # no gradient through the previous iteration's state
    assert all(not r.E_prev.requires_grad for r in res.records)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cpu_cuda_parity():
    torch.manual_seed(0)
    net = DelsNet().eval()
    with torch.no_grad():
        a, ca = _run(net)
        b, cb = _run(net.cuda(), "cuda")
    agree = (a.depth - b.depth.cpu()).abs() <= 1e-3 * a.depth.abs().clamp_min(1e-6)
    assert agree.float().mean() > 0.99
    assert (ca - cb.cpu()).abs().max() < 1e-3


def test_weights_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    net = DelsNet()
    p = str(tmp_path / "w.safetensors")
    save_weights(net, p, {"note": "test"})
    back = load_weights(p)
    for (k, a), (_, b) in zip(net.state_dict().items(), back.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(DelsError, match="not found"):
        load_weights(str(tmp_path / "missing.safetensors"))
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(DelsError, match="not a valid"):
        load_weights(str(bad))
    other = DelsNet(ModelConfig(feature_widths=(8, 16, 24)))
    q = str(tmp_path / "other.safetensors")
    save_weights(other, q)
    import json
    from safetensors.torch import load_file, save_file
    tensors = load_file(q)
    save_file(tensors, q, metadata={"format": "dels-mvs-weights", "config": json.dumps(ModelConfig().to_dict())})
    with pytest.raises(DelsError, match="does not match"):
        load_weights(q)


def test_the_refiner_moves_only_inner_estimates_within_its_reach(tmp_path):
    from dels_blender.core.models.refiner import REACH
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8)).eval()
    # a file with a refiner is version 4 or later (the current one when new) and comes back with it
    p = str(tmp_path / "w.safetensors")
    save_weights(net, p)
    back = load_weights(p)
    assert back.cfg.version == ARCH_VERSION and back.cfg.refiner_width == 8 and back.refiner is not None
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    with torch.no_grad():
        off, _ = _run(net, opts=SearchOptions(refiner=False))
        on, _ = _run(net)
    moved = (on.E - off.E).abs()
    inner = off.valid & ~off.last_outer
    assert moved[inner].max() <= REACH + 1e-6 and (moved[inner] > 0).float().mean() > 0.5
    assert torch.equal(on.E[~inner], off.E[~inner])
    # depth and ΔD follow the moved estimate on the same lines
    assert not torch.equal(on.depth[inner & on.valid], off.depth[inner & on.valid])
    # without the switch the search is the network's without a refiner
    plain = DelsNet(ModelConfig()).eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("refiner.")})
    with torch.no_grad():
        same, _ = _run(plain)
    assert torch.equal(same.E, off.E)


def test_the_refiner_finds_a_shift_it_can_see():
    """Its correlation prior alone (untrained) locates a known sub-pixel shift of a textured image
    better than the estimate it was handed."""
    from dels_blender.core.models.refiner import SubpixelRefiner
    torch.manual_seed(0)
    ref_f = torch.nn.functional.normalize(torch.randn(1, 16, 32, 48), dim=1)
    ref_f = torch.nn.functional.avg_pool2d(ref_f, 3, 1, 1)   # smooth, so bilinear samples vary gently
    ref_f = torch.nn.functional.normalize(ref_f, dim=1)
    shift = 1.25                                              # the source is the reference moved right
    grid_x = (torch.arange(48) + 0.5 - shift) / 48 * 2 - 1
    grid_y = (torch.arange(32) + 0.5) / 32 * 2 - 1
    g = torch.stack(torch.meshgrid(grid_y, grid_x, indexing="ij")[::-1], -1)[None]
    src_f = torch.nn.functional.grid_sample(ref_f, g, align_corners=False, padding_mode="border")
    ys, xs = torch.meshgrid(torch.arange(32) + 0.5, torch.arange(48) + 0.5, indexing="ij")
    center = torch.stack([xs, ys])[None]                      # handed the estimate "no shift"
    direction = torch.zeros_like(center)
    direction[:, 0] = 1.0
    r = SubpixelRefiner(fpn_ch=8, width=8, feat_ch=16)
    with torch.no_grad():
        r.head.weight.zero_()
        r.head.bias.zero_()
        r.prior_gain.fill_(40.0)
        off, _ = r(ref_f, src_f, center, direction)
    inner = off[0, 4:-4, 8:-8]
    assert (inner - shift).abs().median() < 0.3       # handed: 1.25 px off


def _fusion_inputs(H=45, W=70, seed=0):
    """A fused map of a tilted plane with a few wrong patches, three candidates and an image."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    depth = 3.0 + 0.01 * xs + 0.02 * ys
    cand = depth.expand(3, H, W).clone() * (1 + 0.05 * torch.rand(3, H, W, generator=g, dtype=torch.float64))
    depth = depth.clone()
    depth[5:10, 5:12] *= 1.5
    depth[0, :] = 0                                    # no estimate in the first row
    conf = torch.rand(H, W, generator=g, dtype=torch.float64) * (depth > 0)
    image = torch.rand(1, 3, H, W, generator=g)
    return image, depth[None], conf[None], cand[None], (cand > 0)[None]


def test_a_grown_propagation_net_starts_as_the_identity_and_round_trips(tmp_path):
    """v5: a fresh propagation net returns the fused depth and confidence it was given, at any size;
    a file with one comes back with it and its steps; a v4 file still loads without one."""
    from dels_blender.core.models.propagation import PropagationNet, propagate
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8, propagation_width=8)).eval()
    image, depth, conf, cand, cv = _fusion_inputs()
    with torch.no_grad():
        d, c = propagate(net.propagation, image, depth, conf, cand, cv)
    assert d.shape == depth.shape and d.dtype == depth.dtype and c.dtype == conf.dtype
    ok = depth > 0
    assert torch.allclose(d[ok], depth[ok], rtol=5e-3) and torch.allclose(c[ok], conf[ok].clamp(1e-4, 1 - 1e-4), atol=1e-5)
    assert (d[~ok] == 0).all() and (c[~ok] == 0).all()
    p = str(tmp_path / "w5.safetensors")
    save_weights(net, p)
    back = load_weights(p)
    assert back.cfg.version == ARCH_VERSION and back.cfg.propagation_width == 8 and back.propagation is not None
    assert back.propagation.dilations == PropagationNet.DILATIONS
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    v4 = DelsNet(ModelConfig(refiner_width=8, version=4))
    q = str(tmp_path / "w4.safetensors")
    save_weights(v4, q)
    assert load_weights(q).propagation is None


def test_propagation_learns_to_smooth_a_noisy_plane():
    """propagation_loss trains the net: on a plane measured with ±4 % noise, 150 steps take the
    share within 2 % up by more than 10 points (a surface's neighbours say where it is)."""
    from dels_blender.core.models.propagation import PropagationNet, propagation_loss
    torch.manual_seed(0)
    H, W = 48, 64
    g = torch.Generator().manual_seed(0)
    gt = (3.0 + 0.01 * torch.arange(W * 1.0) + 0.02 * torch.arange(H * 1.0)[:, None])[None]
    depth = gt * (1 + 0.04 * (2 * torch.rand(1, H, W, generator=g) - 1))
    cand = depth.expand(1, 3, H, W).clone()
    conf, image = torch.full((1, H, W), 0.5), torch.rand(1, 3, H, W, generator=g)
    net = PropagationNet(8)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    first = None
    for _ in range(150):
        loss, st = propagation_loss(net, image, depth, conf, cand, cand > 0, gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or st
    assert st["l1"] < 0.95 * first["l1"] and st["within2_after"] > st["within2_before"] + 0.1
