"""Geometry-aware fusion on hand-made candidates, and multi-view point fusion."""
import numpy as np
import torch

from dels_blender.core.config import FusionOptions
from dels_blender.core.fusion import fuse_candidates, fuse_views, local_agreement, view_points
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


def test_local_agreement_counts_the_same_surface_in_the_window():
    depth = torch.full((1, 20, 20), 5.0, dtype=torch.float64)
    depth[0, 10, 10] = 7.0            # a lone jump
    depth[0, :, 15:] = 5.05           # a second surface 1 % behind: the same within tol 0.02
    valid = torch.ones_like(depth, dtype=torch.bool)
    valid[0, 0, 0] = False
    a = local_agreement(depth, valid, radius=2, tol=0.02, step=1)
    assert float(a[0, 5, 5]) == 1.0                      # inside a flat patch
    assert abs(float(a[0, 10, 10]) - 1 / 25) < 1e-6      # only itself
    assert abs(float(a[0, 10, 9]) - 24 / 25) < 1e-6      # beside the jump
    assert abs(float(a[0, 1, 1]) - 15 / 25) < 1e-6       # 9 outside the image (padded), 1 not valid
    assert float(a[0, 0, 0]) == 0.0
    # sampling every 2 px sees 9 of the 25
    a2 = local_agreement(depth, valid, radius=2, tol=0.02, step=2)
    assert abs(float(a2[0, 10, 10]) - 1 / 9) < 1e-6 and float(a2[0, 5, 5]) == 1.0
    # a 4 % step is another surface
    depth[0, :, 15:] = 5.2
    assert abs(float(local_agreement(depth, valid, radius=2, tol=0.02, step=1)[0, 5, 14]) - 15 / 25) < 1e-6


def test_coherent_fusion_drops_a_lone_fine_outlier_the_paper_rule_keeps():
    H = W = 16
    good = torch.full((H, W), 4.0, dtype=torch.float64)
    noisy = good * 1.002
    noisy[8, 8] = 6.0                 # source 0: a lone wrong match with the finest ΔD there
    d = torch.stack([noisy, good])
    c = torch.full_like(d, 0.8)
    dd = torch.stack([torch.full((H, W), 0.01), torch.full((H, W), 0.04)]).double()
    v = torch.ones_like(d, dtype=torch.bool)
    paper, _ = fuse_candidates(d, c, dd, v, omega=0.2, eta=0.01)
    coherent, conf = fuse_candidates(d, c, dd, v, omega=0.2, eta=0.01, coherence=0.4, radius=3, tol=0.02, step=1)
    assert float(paper[8, 8]) == 6.0
    assert float(coherent[8, 8]) == 4.0 and abs(float(conf[8, 8]) - 0.8) < 1e-9
    # elsewhere both candidates are equally coherent: the finer ΔD still wins and the two are averaged
    assert torch.allclose(coherent[2, 2], torch.tensor(4.004, dtype=torch.float64))
    assert torch.equal(coherent[:4], paper[:4])
    # unconfident candidates stay out of N_ω whatever their coherence
    c2 = c.clone()
    c2[1] = 0.1
    kept, _ = fuse_candidates(d, c2, dd, v, omega=0.2, eta=0.01, coherence=0.4, radius=3, tol=0.02, step=1)
    assert float(kept[8, 8]) == 6.0


def test_pipeline_fuses_each_view_by_its_fusion_options(tmp_path):
    """The pipeline's per-view depth is fuse_candidates of its own candidates under the job's
    FusionOptions: coherent by default, the paper's rule with coherent=False."""
    import dataclasses
    from dels_blender.core.config import DelsConfig, SearchOptions
    from dels_blender.core.models import DelsNet
    from dels_blender.core.pipeline import reconstruct
    from training.evaluate import validation_scenes
    from training.fusion_cache import raw_fused
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet().eval()
    base = DelsConfig(num_sources=3, max_size=0, device="cpu", refs=list(gts), threads=1,
                      search=SearchOptions(iterations=(1, 1, 2)),
                      fusion=FusionOptions(beta=0.0, fuse_all=False, smooth=False, edge_select=False))
    fused = {}
    for coherent in (True, False):
        cfg = dataclasses.replace(base, fusion=dataclasses.replace(base.fusion, coherent=coherent))
        vr = reconstruct(scene, cfg, model=net, keep_candidates=True).views[0]
        st = lambda k: torch.stack([torch.from_numpy(c[k]) for c in vr.candidates])
        fo = cfg.fusion
        D, C = fuse_candidates(st("depth"), st("confidence"), st("delta_depth"), st("depth") > 0, fo.omega, fo.eta,
                               coherence=fo.coherence_weight if coherent else 0.0,
                               radius=fo.coherence_radius, tol=fo.coherence_tol, step=fo.coherence_step)
        assert np.allclose(vr.depth, D.numpy()) and np.allclose(vr.confidence, C.numpy())
        # the propagation net's cached data (training.fusion_cache) is this same fusion of the kept candidates
        assert all(np.allclose(x, y) for x, y in zip(raw_fused(vr, fo), (D.numpy(), C.numpy())))
        fused[coherent] = vr.depth
    assert FusionOptions().coherent
    assert not np.array_equal(fused[True], fused[False])    # the two rules differ on random weights


def test_pipeline_propagates_each_fused_view_where_the_weights_have_the_net():
    """With a propagation net in the weights the per-view depth is propagate() of the fused one (the
    view's image, fused confidence and candidates its other inputs) and the confidence stays the fused
    one; FusionOptions(propagate=False) leaves the fused map as it was."""
    import dataclasses
    from dels_blender.core.config import DelsConfig, SearchOptions
    from dels_blender.core.models import DelsNet, ModelConfig
    from dels_blender.core.models.propagation import propagate
    from dels_blender.core.pipeline import reconstruct
    from training.evaluate import validation_scenes
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(propagation_width=8)).eval()
    with torch.no_grad():   # an identity-initialised head would hide whether it ran
        net.propagation.head.weight.normal_(0, 0.05)
    # one search: a second one would start from the propagated map in one run and the fused one in the other
    base = DelsConfig(num_sources=3, max_size=0, device="cpu", refs=list(gts), threads=1,
                      search=SearchOptions(iterations=(1, 1, 2), second_search=False),
                      fusion=FusionOptions(beta=0.0, fuse_all=False, smooth=False, edge_select=False))
    off = reconstruct(scene, dataclasses.replace(base, fusion=dataclasses.replace(base.fusion, propagate=False)),
                      model=net, keep_candidates=True).views[0]
    on = reconstruct(scene, base, model=net).views[0]
    cand = torch.stack([torch.from_numpy(c["depth"]) for c in off.candidates])[None]
    image = torch.from_numpy(off.image).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        D, C = propagate(net.propagation, image, torch.from_numpy(off.depth)[None], torch.from_numpy(off.confidence)[None],
                         cand, cand > 0)
    assert np.allclose(on.depth, D[0].numpy(), rtol=1e-5) and np.array_equal(on.confidence, off.confidence)
    assert not np.allclose(C[0].numpy(), off.confidence, atol=1e-3), "the net's confidence differs: a weak test"
    assert not np.allclose(on.depth, off.depth)
    assert ((on.depth > 0) == (off.depth > 0)).all()


def _one_round_job(**fusion):
    """A 96x72 split scene, random weights and a one-search job on it (its one round the last) with `fusion`'s
    FusionOptions beside beta 0 and no multi-view fusion."""
    from dels_blender.core.config import DelsConfig, SearchOptions
    from dels_blender.core.models import DelsNet
    from training.evaluate import validation_scenes
    scene, gts = next(validation_scenes(1, 96, 72))
    torch.manual_seed(0)
    net = DelsNet().eval()
    base = DelsConfig(num_sources=3, max_size=0, device="cpu", refs=list(gts), threads=1,
                      search=SearchOptions(iterations=(1, 1, 2), second_search=False),
                      fusion=FusionOptions(beta=0.0, fuse_all=False, **fusion))
    return scene, net, base


def test_pipeline_smooths_each_view_last_where_the_options_say_so():
    """FusionOptions(smooth=True), the default, gives each view smooth_planes of the depth it has without it, under
    the same confidence; smooth=False leaves that depth as it is."""
    import dataclasses
    from dels_blender.core.pipeline import reconstruct
    from dels_blender.core.plane_smoothing import smooth_planes
    assert FusionOptions().smooth
    # one search: a second one would start from the smoothed map in one run and the rough one in the other
    scene, net, base = _one_round_job(edge_select=False)
    on = reconstruct(scene, base, model=net).views[0]
    off = reconstruct(scene, dataclasses.replace(base, fusion=dataclasses.replace(base.fusion, smooth=False)),
                      model=net).views[0]
    expect = smooth_planes(torch.from_numpy(off.depth), torch.from_numpy(off.confidence)).numpy()
    assert np.allclose(on.depth, expect, rtol=1e-5) and np.array_equal(on.confidence, off.confidence)
    assert not np.allclose(on.depth, off.depth, rtol=1e-3)
    assert ((on.depth > 0) == (off.depth > 0)).all()


def test_pipeline_selects_at_depth_edges_in_the_last_round_only():
    """FusionOptions(edge_select=True), the default, gives the last round's map select_at_edges of the map it has
    without it (the view's image, confidence and candidates its other inputs), under the same confidence; a round that
    another follows (finish_view's last=False) leaves it out."""
    import dataclasses
    from dels_blender.core.edge_selection import select_at_edges
    from dels_blender.core.pipeline import finish_view, reconstruct
    assert FusionOptions().edge_select
    scene, net, base = _one_round_job()   # one search, so that its round is the last
    on = reconstruct(scene, base, model=net).views[0]
    off = reconstruct(scene, dataclasses.replace(base, fusion=dataclasses.replace(base.fusion, edge_select=False)),
                      model=net, keep_candidates=True).views[0]
    st = lambda k: torch.stack([torch.from_numpy(c[k]) for c in off.candidates])  # noqa: E731
    expect, changed = select_at_edges(torch.from_numpy(off.image), torch.from_numpy(off.depth),
                                      torch.from_numpy(off.confidence), st("depth"), st("confidence"))
    assert changed > 0, "random weights give edges to select at: a weak test otherwise"
    assert np.allclose(on.depth, expect.numpy()) and np.array_equal(on.confidence, off.confidence)
    fo = FusionOptions(plane_fill=False, smooth=False, weak_fill=False)
    args = (off.image, torch.from_numpy(off.depth), torch.from_numpy(off.confidence), st("depth"), st("confidence"), fo)
    assert torch.equal(finish_view(*args, last=False)[0], torch.from_numpy(off.depth))
    assert torch.allclose(finish_view(*args)[0], expect)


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
