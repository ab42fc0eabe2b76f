"""Training pairs: a cropped reference is the same camera looking at the same points (its K is
shifted, nothing else), so its ground truth and visibility are the full view's, sliced."""
import numpy as np
import pytest

from training.pairs import crop_reference, sample_pair, visibility
from training.synth import make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(3, num_views=3, width=128, height=96)


def test_crop_is_the_same_camera(scene):
    v0, v1 = scene.views[0], scene.views[1]
    rng = np.random.default_rng(5)
    y0, x0, Kc = crop_reference(v0.depth, v0.K, (48, 64), rng)
    assert y0 % 4 == 0 and x0 % 4 == 0 and 0 <= y0 <= 48 and 0 <= x0 <= 64
    # a window pixel's ray through the shifted K is the full image's ray at (x0 + i, y0 + j)
    i, j = 17, 30
    ray_c = np.linalg.inv(Kc) @ [i + 0.5, j + 0.5, 1.0]
    ray_f = np.linalg.inv(v0.K) @ [x0 + i + 0.5, y0 + j + 0.5, 1.0]
    assert np.allclose(ray_c, ray_f)
    full = visibility(v0.depth, v0.K, v0.cam_from_world, v1.depth, v1.K, v1.cam_from_world)
    win = visibility(v0.depth[y0:y0 + 48, x0:x0 + 64], Kc, v0.cam_from_world,
                     v1.depth, v1.K, v1.cam_from_world)
    assert np.array_equal(win, full[y0:y0 + 48, x0:x0 + 64])
    assert win.any()


def test_sample_pair_crops_the_reference_only(scene):
    p = sample_pair(scene.views, np.random.default_rng(0), crop=(48, 64))
    assert p["ref_image"].shape == (48, 64, 3) and p["depth"].shape == (48, 64)
    assert p["visible"].shape == (48, 64) and p["src_image"].shape == (96, 128, 3)
    assert p["ref_image"].flags.c_contiguous and p["depth"].dtype == np.float32
    d = p["depth"][p["depth"] > 0]
    assert d.min() * 0.7 <= p["depth0"] <= d.max() * 1.4
    # no crop asked, or a crop of the whole image: the pair is the full views
    q = sample_pair(scene.views, np.random.default_rng(0), crop=(96, 128))
    assert q["ref_image"].shape == (96, 128, 3) and np.array_equal(q["K_ref"], scene.views[0].K)


def test_train_step_on_a_cropped_reference(scene):
    import torch
    from dels_blender.core.config import SearchOptions
    from dels_blender.core.models import DelsNet, ModelConfig
    from training.pairs import make_batch
    from training.train import train_step
    torch.manual_seed(0)
    net = DelsNet(ModelConfig()).train()
    rng = np.random.default_rng(1)
    batch = make_batch([sample_pair(scene.views, rng, crop=(48, 64)) for _ in range(2)], "cpu")
    assert batch["ref"].shape[-2:] == (48, 64) and batch["src"].shape[-2:] == (96, 128)
    loss, m = train_step(net, batch, SearchOptions(), (2, 1, 0), True, True)
    loss.backward()
    assert torch.isfinite(loss) and 0 <= m["acc"] <= 1
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.fpn.parameters() if p.dim() > 1)


def test_train_step_with_the_other_sources_uses_the_multi_view_correlation(scene):
    """sample_pair's other_sources: the scene's remaining view (not the reference, not the source), the pair
    itself as without them; a batch with them is searched with the multi-view correlation, so its logits differ
    from the pair's on the same batch, and the other source's features get gradient through it."""
    import torch
    from dels_blender.core.config import SearchOptions
    from dels_blender.core.models import DelsNet, ModelConfig
    from training.pairs import make_batch
    from training.train import train_step
    a = sample_pair(scene.views, np.random.default_rng(4), crop=(48, 64), pose_noise_px=2.0, other_sources=2)
    b = sample_pair(scene.views, np.random.default_rng(4), crop=(48, 64), pose_noise_px=2.0)
    assert all(np.array_equal(a[k], b[k]) for k in b if k != "depth0") and a["depth0"] == b["depth0"]
    assert len(a["other_images"]) == 1   # 3 views: one left beside the reference and the source
    used = [i for i, v in enumerate(scene.views) if np.array_equal(v.image, a["other_images"][0])]
    src = [i for i, v in enumerate(scene.views) if np.array_equal(v.image, a["src_image"])]
    assert used and src and used[0] not in (0, src[0])
    assert not np.array_equal(a["T_others"][0], scene.views[used[0]].cam_from_world)   # its own pose noise
    torch.manual_seed(0)
    net = DelsNet(ModelConfig()).train()
    batch = make_batch([a, a], "cpu")
    assert batch["others"][0]["image"].shape == batch["src"].shape
    pair = {k: v for k, v in batch.items() if k != "others"}
    with torch.no_grad():
        l_pair, _ = train_step(net, pair, SearchOptions(), (2, 1, 0), True, True)
    other = batch["others"][0]["image"].requires_grad_(True)
    loss, m = train_step(net, batch, SearchOptions(), (2, 1, 0), True, True)
    assert torch.isfinite(loss) and 0 <= m["acc"] <= 1
    assert abs(loss.item() - l_pair.item()) > 1e-4
    loss.backward()
    assert other.grad is not None and other.grad.abs().sum() > 0   # the loss reaches the other source's pixels
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.fpn.parameters() if p.dim() > 1)
    # a batch whose pairs lack other sources is a pair batch
    assert "others" not in make_batch([a, b], "cpu")


def test_refiner_step_with_the_other_sources_refines_the_multi_view_search(scene):
    """--refiner-only --multiview: a batch with other sources gives the refiner the multi-view search's estimates
    (the pipeline's multi-view candidates), so its loss differs from the pair's on the same batch, and only the
    refiner gets gradient."""
    import torch
    from dels_blender.core.models import DelsNet, ModelConfig
    from training.pairs import make_batch
    from training.train import refiner_step
    a = sample_pair(scene.views, np.random.default_rng(4), crop=(48, 64), pose_noise_px=0.0, other_sources=2)
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8)).eval()
    net.refiner.train()
    batch = make_batch([a, a], "cpu")
    pair = {k: v for k, v in batch.items() if k != "others"}
    l_pair, m_pair = refiner_step(net, pair)
    loss, m = refiner_step(net, batch)
    assert torch.isfinite(loss) and 0 <= m["near"] <= 1
    assert abs(loss.item() - l_pair.item()) > 1e-6 or m["near"] != m_pair["near"]
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.refiner.parameters())
    assert all(p.grad is None for n, p in net.named_parameters() if not n.startswith("refiner."))


def test_a_batch_comes_from_one_render_scale():
    from training.pairs import make_batch
    from training.train import ScenePool
    pool = ScenePool(3, seed0=0, width=32, height=32, views=3, render_scales=(1, 2))
    assert {sc.views[0].image.shape[0] for sc in pool.scenes} == {32, 64}
    rng = np.random.default_rng(0)
    sizes = set()
    for _ in range(6):
        b = make_batch(pool.pairs(3, rng), "cpu")
        assert b["ref"].shape[-2:] == (32, 32)
        sizes.add(b["src"].shape[-1])
    assert sizes == {32, 64}


def test_worker_processes_render_the_same_scenes_and_refresh_without_waiting():
    """--workers: the pool is filled by other processes with exactly the scenes the seeds give
    inline, and a refresh swaps in finished scenes (new seeds) without blocking the step."""
    import time
    from training.train import ScenePool
    inline = ScenePool(2, seed0=5, width=32, height=24, views=2)
    pool = ScenePool(2, seed0=5, width=32, height=24, views=2, workers=1)
    try:
        for a, b in zip(inline.scenes, pool.scenes):
            assert np.array_equal(a.views[0].image, b.views[0].image) and np.array_equal(a.views[1].depth, b.views[1].depth)
        assert pool.next_seed == 8 and len(pool.pending) == 1        # seeds 5, 6 in the pool, 7 rendering
        before = [id(sc) for sc in pool.scenes]
        deadline = time.time() + 60
        while not pool.pending[0].done() and time.time() < deadline:
            time.sleep(0.1)
        pool.refresh(1, np.random.default_rng(0))
        assert sum(id(sc) not in before for sc in pool.scenes) == 1 and pool.next_seed == 9
        t = time.time()
        pool.refresh(1, np.random.default_rng(1))                    # seed 8 done or not: no wait
        assert time.time() - t < 0.5
    finally:
        pool.close()


def test_pose_noise_turns_the_source_about_its_centre(scene):
    from training.pairs import perturb_camera
    v1 = scene.views[1]
    rng = np.random.default_rng(2)
    T = perturb_camera(v1.cam_from_world, v1.K, 4.0, rng)
    R0, t0, R, t = v1.cam_from_world[:3, :3], v1.cam_from_world[:3, 3], T[:3, :3], T[:3, 3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.allclose(-R.T @ t, -R0.T @ t0)   # same centre
    angle = np.arccos(np.clip((np.trace(R @ R0.T) - 1) / 2, -1, 1))
    assert 0 < angle * v1.K[0, 0] <= 4.0 + 1e-9                                     # at most 4 px
    # the network gets the turned camera, the labels follow the true match along its line, the
    # visibility stays the true geometry's (less where the match has no depth in front)
    from training.pairs import match_depth
    a = sample_pair(scene.views, np.random.default_rng(7), pose_noise_px=3.0)
    b = sample_pair(scene.views, np.random.default_rng(7))
    assert not np.allclose(a["T_src"], b["T_src"]) and a["depth0"] == b["depth0"]
    assert not (a["visible"] & ~b["visible"]).any() and a["visible"].mean() > 0.8 * b["visible"].mean()
    vr = scene.views[0]
    s = next(v for v in scene.views if np.array_equal(v.image, a["src_image"]))
    assert np.array_equal(a["depth"], match_depth(b["depth"], vr.K, vr.cam_from_world, s.K, s.cam_from_world,
                                                  a["T_src"]))


def _project(K, T, K_ref, T_ref, depth):
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.linalg.inv(K_ref) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    rel = T @ np.linalg.inv(T_ref)
    q = K @ (rel[:3, :3] @ (rays * depth.ravel()) + rel[:3, 3:])
    return q[:2] / q[2]


def test_match_depth_is_where_the_true_match_lies_along_the_given_line(scene):
    from training.pairs import match_depth, turn_camera
    vr, vs = scene.views[0], scene.views[1]
    same = match_depth(vr.depth, vr.K, vr.cam_from_world, vs.K, vs.cam_from_world, vs.cam_from_world)
    m = vr.depth > 0
    assert np.allclose(same[m], vr.depth[m], rtol=1e-5)
    T = turn_camera(vs.cam_from_world, vs.K, np.array([0.3, 1.0, 0.2]), 2.0)
    d = match_depth(vr.depth, vr.K, vr.cam_from_world, vs.K, vs.cam_from_world, T)
    ok = (d > 0).ravel() & m.ravel()
    assert ok.mean() > 0.8 * m.mean()
    true_match = _project(vs.K, vs.cam_from_world, vr.K, vr.cam_from_world, vr.depth)[:, ok]
    at = _project(vs.K, T, vr.K, vr.cam_from_world, d)[:, ok]
    near = _project(vs.K, T, vr.K, vr.cam_from_world, d * 1.001)[:, ok]
    gap, line = true_match - at, near - at
    cos = np.abs((gap * line).sum(0)) / (np.linalg.norm(gap, axis=0) * np.linalg.norm(line, axis=0) + 1e-12)
    # the match is reached across the line, never along it; and no nearer than the true depth's point
    assert np.percentile(cos, 99) < 1e-3
    at_true = _project(vs.K, T, vr.K, vr.cam_from_world, vr.depth)[:, ok]
    assert (np.linalg.norm(gap, axis=0) <= np.linalg.norm(true_match - at_true, axis=0) + 1e-6).all()


def test_turn_camera_moves_the_image_by_the_asked_pixels(scene):
    """Turned about its own y axis by 5 px' worth, the camera sees a far point 5 px to the side."""
    from training.pairs import turn_camera
    v = scene.views[0]
    R, t = v.cam_from_world[:3, :3], v.cam_from_world[:3, 3]
    centre = -R.T @ t
    X = centre + R.T @ np.array([0.0, 0.0, 1e3])          # on the optical axis, far away
    T = turn_camera(v.cam_from_world, v.K, np.array([0.0, 1.0, 0.0]), 5.0)

    def pix(cam):
        q = v.K @ (cam[:3, :3] @ X + cam[:3, 3])
        return q[:2] / q[2]
    shift = pix(T) - pix(v.cam_from_world)
    assert abs(np.hypot(*shift) - 5.0) < 0.01 and abs(shift[1]) < 1e-6
    assert np.allclose(-T[:3, :3].T @ T[:3, 3], centre)


def test_a_per_pixel_start_is_a_first_round_like_map_of_the_labels(scene):
    """pairs.pixel_start: the labels where known, with smooth errors, wrong patches and holes; the
    constant start where the truth is 0; seeded; and make_batch stacks it beside constant starts."""
    import torch
    from training.pairs import make_batch, pixel_start
    rng = np.random.default_rng(2)
    shares = []
    for _ in range(12):
        p = sample_pair(scene.views, rng, crop=(48, 64), pose_noise_px=2, per_pixel_start=True)
        d, s = p["depth"], p["depth0"]
        assert s.shape == d.shape and s.dtype == np.float64 and np.isfinite(s).all() and (s > 0).all()
        known = d > 0
        shares.append(float((np.abs(s - d)[known] < 0.02 * d[known]).mean()))
    # mostly right, never all right, as a first round's map
    assert 0.3 < np.mean(shares) < 0.9 and min(shares) < 0.95
    depth = scene.views[0].depth.copy()
    depth[:10] = 0
    a = pixel_start(depth, 3.0, np.random.default_rng(7))
    assert np.array_equal(a, pixel_start(depth, 3.0, np.random.default_rng(7)))
    # where the truth is 0 the start is the constant one (unless a wrong patch covers it)
    assert np.median(a[:10]) == pytest.approx(3.0)
    q = sample_pair(scene.views, np.random.default_rng(0), crop=(48, 64))
    batch = make_batch([p, q], "cpu")
    assert batch["depth0"].shape == (2, 48, 64) and batch["depth0"].dtype == torch.float64
    assert torch.equal(batch["depth0"][1], torch.full((48, 64), q["depth0"], dtype=torch.float64))
    assert make_batch([q, q], "cpu")["depth0"].shape == (2,)
