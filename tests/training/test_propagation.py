"""The propagation net's data (cached fusions) and training: grows, trains alone, resumes."""
import json
import os

import numpy as np
import torch

from dels_blender.core.errors import DelsError
from dels_blender.core.models import DelsNet, ModelConfig
from dels_blender.core.weights_io import load_weights, save_weights, weights_info
from training import fusion_cache, train_propagation
from training.train import extend_propagation


def test_cached_fusions_train_the_propagation_net_alone_and_resume(tmp_path, capsys):
    torch.manual_seed(0)
    w = str(tmp_path / "w.safetensors")
    save_weights(DelsNet(ModelConfig(refiner_width=8, version=4)).eval(), w, {"er_steps": 7})
    net = load_weights(w)
    data = tmp_path / "fusions"
    data.mkdir()
    made = []
    for i in (1, 2, 10):  # scene 10's seed ends in 0: held out
        try:
            made.append(fusion_cache.cache_scene(i, net, str(data), width=96, height=72, sources=2))
        except DelsError:
            pass
    assert len(made) >= 2
    z = np.load(made[0])
    assert z["image"].shape == (72, 96, 3) and z["depth"].shape == z["gt"].shape == (72, 96)
    # each source's candidate from its pair, and its multi-view one (the pipeline's default since session 29)
    assert z["cand_depth"].shape[1:] == (72, 96) and 2 <= z["cand_depth"].shape[0] <= 4
    assert z["cand_delta_depth"].shape == z["cand_depth"].shape  # so that the fusion can be rerun from the cache
    assert (z["cand_delta_depth"][z["cand_depth"] > 0] > 0).all()
    assert int(z["seed"]) >= fusion_cache.FUSION_SEED0 and (z["depth"] > 0).mean() > 0.5
    st, log = str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    common = ["--data", str(data), "--weights", w, "--state", st, "--log", log, "--crop", "64x64",
              "--batch", "2", "--threads", "1", "--eval-every", "20"]
    assert train_propagation.main(["--steps", "1"] + common) == 2       # nothing to train yet
    assert "--grow" in capsys.readouterr().err
    before = load_weights(w).state_dict()
    assert train_propagation.main(["--grow", "8", "--steps", "3"] + common) == 0
    grown = load_weights(w)
    assert grown.cfg.version == 5 and grown.cfg.propagation_width == 8
    after = grown.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "a frozen part moved"
    info = weights_info(w)
    assert info["propagation_steps"] == 3 and info["er_steps"] == 7
    assert torch.load(st, weights_only=True)["propagation_step"] == 3
    assert train_propagation.main(["--steps", "20"] + common) == 0     # resumes: one log line
    last = json.loads(open(log).read().splitlines()[-1])
    assert last["step"] == 23 and "within2_after" in last
    resumed = load_weights(w).state_dict()
    assert any(not torch.equal(after[k], resumed[k]) for k in after if k.startswith("propagation."))
    # longer propagation steps grow into the trained file (v6) and the optimiser state still resumes
    assert train_propagation.main(["--dilations", "1,2,4,8,16,32,1", "--candidates", "2", "--steps", "2"] + common) == 0
    longer = load_weights(w)
    assert longer.cfg.version == 6 and longer.propagation.dilations == (1, 2, 4, 8, 16, 32, 1)
    assert longer.propagation.candidates == 2 and not longer.propagation.planar
    assert torch.load(st, weights_only=True)["propagation_step"] == 25
    # a second pass (v7) trains alone, on what the first makes of the fusions
    one = load_weights(w).state_dict()
    assert train_propagation.main(["--passes", "2", "--steps", "2"] + common) == 0
    two = load_weights(w)
    assert two.cfg.propagation_passes == 2 and two.cfg.version == 7
    after_pass = two.state_dict()
    assert all(torch.equal(one[k], after_pass[k]) for k in one), "the first pass or a frozen part moved"
    stem = "stem.0.0.weight"
    assert not torch.equal(after_pass["propagation_next.0." + stem], one["propagation." + stem])
    assert torch.load(st, weights_only=True)["propagation_step"] == 27


def test_fusions_with_different_numbers_of_candidates_batch_together():
    """A file of the multi-view search (two candidates per source) batches with one of pairs only, and with one
    whose selection skipped a source: the shorter get empty candidates, which count as no candidate."""
    rng = np.random.default_rng(0)

    def sample(n):
        return dict(image=rng.integers(0, 255, (8, 10, 3), dtype=np.uint8), depth=rng.random((8, 10), np.float32) + 1,
                    confidence=rng.random((8, 10)).astype(np.float16), gt=rng.random((8, 10), np.float32) + 1,
                    cand_depth=rng.random((n, 8, 10), np.float32) + 1,
                    cand_confidence=rng.random((n, 8, 10)).astype(np.float16))

    samples = [sample(8), sample(4), sample(3)]
    b = train_propagation.as_batch(samples, "cpu")
    assert b["cand_depth"].shape == b["cand_confidence"].shape == b["cand_valid"].shape == (3, 8, 8, 10)
    assert b["cand_valid"].sum((2, 3)).tolist() == [[80] * 8, [80] * 4 + [0] * 4, [80] * 3 + [0] * 5]
    assert torch.equal(b["cand_depth"][1, :4], torch.as_tensor(samples[1]["cand_depth"]))
    assert b["image"].shape == (3, 3, 8, 10) and float(b["image"].max()) <= 1.0


def test_an_extended_propagation_net_keeps_what_it_learnt():
    """Longer steps and a choice among candidates (v6) grow into a trained net: the old steps keep
    their head rows, the new parts start shut, so the depths barely move, twice over (a net that
    already chooses gets longer steps); steps out of the old order and a new candidate count are refused."""
    from dels_blender.core.models.propagation import propagate
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8, propagation_width=8, version=5)).eval()
    g = torch.Generator().manual_seed(1)
    H, W = 40, 56
    depth = (2 + torch.rand(1, H, W, generator=g)) * (torch.rand(1, H, W, generator=g) > 0.1)
    cand = (depth * (1 + 0.3 * torch.rand(1, 3, H, W, generator=g))) * (torch.rand(1, 3, H, W, generator=g) > 0.2)
    args = (torch.rand(1, 3, H, W, generator=g), depth, torch.rand(1, H, W, generator=g), cand, cand > 0,
            torch.rand(1, 3, H, W, generator=g))
    ok = depth > 0
    for dil, c, planar in (((1, 2, 4, 8, 16, 32, 64, 1), 2, False), ((1, 2, 4, 8, 16, 32, 64, 32, 1), 2, True),
                           ((1, 2, 4, 8, 16, 32, 64, 32, 16, 1), 2, True)):
        with torch.no_grad():  # a "trained" net: every step and input in use somewhere
            for p in net.propagation.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
            net.propagation.head.bias.copy_(torch.randn(net.propagation.head.bias.shape, generator=g))  # gates open
            d0, c0 = propagate(net.propagation, *args)
        grown = extend_propagation(net, dil, c, planar).eval()
        assert grown.cfg.version == 6 and grown.propagation.dilations == dil and grown.propagation.candidates == c
        assert grown.propagation.planar == planar
        with torch.no_grad():
            d1, c1 = propagate(grown.propagation, *args)
        assert ((d1[ok] - d0[ok]).abs() / d0[ok]).max() < 5e-3 and torch.allclose(c0, c1, atol=1e-6)
        assert ((d0[ok] - depth[ok]).abs() / depth[ok]).max() > 0.02, "the old steps did nothing: a weak test"
        net = grown
    for bad in (dict(dilations=(2, 1, 4, 8, 16, 1)), dict(candidates=3), dict(planar=False)):
        try:
            extend_propagation(net, **bad)
        except ValueError as e:
            assert "not in that order" in str(e) or "cannot change" in str(e) or "cannot remove" in str(e)
        else:
            raise AssertionError(f"{bad} was accepted")


def test_an_extended_net_keeps_its_adam_moments_where_its_rows_go():
    """Resuming into an extended net keeps what Adam has learnt of the old rows (a reset there jolted
    the trained steps in session 21); the new rows start without momentum and with their tensor's
    median second moment, and parameters that did not change shape keep theirs untouched."""
    from training.train_propagation import carried_adam_state
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8, propagation_width=8)).eval()
    old = net.propagation
    opt = torch.optim.Adam(old.parameters(), lr=1e-3)
    for _ in range(2):
        opt.zero_grad()
        sum((p * torch.randn_like(p)).sum() for p in old.parameters()).backward()
        opt.step()
    saved = opt.state_dict()
    grown = extend_propagation(net, (1, 2, 4, 8, 16, 32, 1), 2, True).propagation
    carried = carried_adam_state(saved, old, grown)
    names = [n for n, _ in grown.named_parameters()]
    shapes = dict(grown.named_parameters())
    fresh = torch.optim.Adam(grown.parameters(), lr=1e-3)
    fresh.load_state_dict(carried)  # fits the grown net
    for i, n in enumerate(names):
        st, was = carried["state"][i], saved["state"][i]
        assert st["exp_avg"].shape == shapes[n].shape
        if n not in ("head.weight", "head.bias", "stem.0.0.weight"):
            assert st["exp_avg"] is was["exp_avg"]
    h = names.index("head.bias")
    avg, sq, was = carried["state"][h]["exp_avg"], carried["state"][h]["exp_avg_sq"], saved["state"][h]
    lo, ln = old.layout, grown.layout
    for group, new_step in (("logits", 6), ("gates", 6)):  # the last old step (dilation 1) is now the 7th
        (a, size), (b, _) = lo[group], ln[group]
        per = size // 6
        assert torch.equal(avg[b + per * new_step:b + per * (new_step + 1)], was["exp_avg"][a + per * 5:a + per * 6])
        assert torch.equal(avg[b + per * 5:b + per * 6], torch.zeros(per))  # the new step 32
        assert torch.allclose(sq[b + per * 5:b + per * 6], was["exp_avg_sq"].median().expand(per))
    c0 = lo["confidence"][0]
    assert avg[ln["confidence"][0]] == was["exp_avg"][c0]
    p0, pn = ln["planar"]
    assert torch.equal(avg[p0:p0 + pn], torch.zeros(pn))
    s = names.index("stem.0.0.weight")
    stem, stem_was = carried["state"][s]["exp_avg"], saved["state"][s]["exp_avg"]
    assert torch.equal(stem[:, :stem_was.shape[1]], stem_was) and not stem[:, stem_was.shape[1]:].any()


def test_a_second_propagation_pass_starts_shut_and_trains_alone(tmp_path):
    """A pass added to a trained propagation net (v7) is a copy of it with its gates shut: the depths
    barely move until it is trained; the CLI then trains that pass only, on what the first makes."""
    from dels_blender.core.models.propagation import propagate
    from training.train import add_propagation_pass
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8, propagation_width=8, propagation_planar=True, version=6)).eval()
    g = torch.Generator().manual_seed(1)
    H, W = 40, 56
    depth = (2 + torch.rand(1, H, W, generator=g)) * (torch.rand(1, H, W, generator=g) > 0.1)
    cand = (depth * (1 + 0.3 * torch.rand(1, 3, H, W, generator=g))) * (torch.rand(1, 3, H, W, generator=g) > 0.2)
    args = (torch.rand(1, 3, H, W, generator=g), depth, torch.rand(1, H, W, generator=g), cand, cand > 0)
    with torch.no_grad():  # a "trained" first pass with its gates open
        for p in net.propagation.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        net.propagation.head.bias.copy_(torch.randn(net.propagation.head.bias.shape, generator=g))
        d1, _ = propagate(net.propagation_passes(), *args)
    two = add_propagation_pass(net).eval()
    assert two.cfg.version == 7 and two.cfg.propagation_passes == 2 and len(two.propagation_passes()) == 2
    ok = depth > 0
    with torch.no_grad():
        d2, _ = propagate(two.propagation_passes(), *args)
        again, _ = propagate([two.propagation, two.propagation], *args)  # the copy with its gates open
    assert ((d1[ok] - depth[ok]).abs() / depth[ok]).max() > 0.02, "the first pass did nothing: a weak test"
    assert ((d2[ok] - d1[ok]).abs() / d1[ok]).max() < 5e-3
    assert ((again[ok] - d1[ok]).abs() / d1[ok]).max() > 0.02, "shutting the gates changed nothing: a weak test"
    w = str(tmp_path / "two.safetensors")
    save_weights(two, w, {})
    back = load_weights(w)
    assert back.cfg.propagation_passes == 2 and all(
        torch.equal(a, b) for a, b in zip(back.state_dict().values(), two.state_dict().values()))
    # every pass of a file of several is extended alike (they share one configuration), each nearly as it was
    with torch.no_grad():  # the second pass "trained" too, so that losing it would show
        two.propagation_next[0].head.bias.copy_(torch.randn(two.propagation_next[0].head.bias.shape, generator=g))
        d2, _ = propagate(two.propagation_passes(), *args)
    assert ((d2[ok] - d1[ok]).abs() / d1[ok]).max() > 0.02, "the second pass did nothing: a weak test"
    wide = extend_propagation(two, (1, 2, 4, 8, 16, 32, 1), 2).eval()
    assert [p.candidates for p in wide.propagation_passes()] == [2, 2]
    assert all(p.dilations == (1, 2, 4, 8, 16, 32, 1) for p in wide.propagation_passes())
    with torch.no_grad():
        d3, _ = propagate(wide.propagation_passes(), *args, torch.rand(1, 3, H, W, generator=g))
    assert ((d3[ok] - d2[ok]).abs() / d2[ok]).max() < 5e-3


def test_the_split_s_cached_fusions_score_a_propagation_net(tmp_path, capsys):
    """fusion_cache --split validation caches the split's own scenes (never training ones) and
    score_propagation scores a file's passes on them as evaluate counts it: 0 passes change nothing,
    the β filter only drops depths."""
    from training import score_propagation
    from training.synth import is_validation_seed
    torch.manual_seed(0)
    net = DelsNet(ModelConfig(refiner_width=8, propagation_width=8, version=6)).eval()
    with torch.no_grad():  # gates open, so that the pass moves depths
        net.propagation.head.bias.copy_(torch.randn(net.propagation.head.bias.shape))
    w = str(tmp_path / "w.safetensors")
    save_weights(net, w, {})
    data = tmp_path / "val"
    data.mkdir()
    path = fusion_cache.cache_scene(0, load_weights(w), str(data), width=96, height=72, sources=2, split="validation")
    seed = int(np.load(path)["seed"])
    assert is_validation_seed(seed) and os.path.basename(path) == f"val_{seed:08d}.npz"
    assert fusion_cache.fusion_path(str(data), 0) != path  # the training scene 0 is another file

    def score(*extra):
        assert score_propagation.main(["--weights", w, "--data", str(data / "val_*.npz"), "--threads", "1", *extra]) is None
        return json.loads(capsys.readouterr().out.splitlines()[-1])

    none, moved, unfiltered = (score("--passes", "0", "--no-plane-fill", "--no-smoothing", "--no-edge-select"), score(),
                               score("--beta", "0"))
    assert none["files"] == 1 and all(none[k] == none[f"before_{k}"] for k in score_propagation.KEYS)
    assert moved["before_ca<2%"] == none["before_ca<2%"] and moved["ca<5%"] != none["ca<5%"]
    assert unfiltered["before_ca<5%"] >= moved["before_ca<5%"] and unfiltered["before_ca<5%"] > 0


def test_a_scene_folder_s_fusions_score_the_shipped_propagation_plane_fill_and_smoothing(tmp_path, capsys):
    """fusion_cache --scene caches a folder with ground truth (the bundled sample) as scene_NN.npz, the raw
    fused maps (no propagation, no plane fill: the cache is what they start from), and score_propagation
    scores the shipped file on them: its propagation and the plane fill each gain within 2 %, and the fill
    never loses a pixel within 2 % (it fills only what the β filter drops); the plane smoothing after it gains too,
    and so does the depth-edge selection last."""
    from training import score_propagation
    sample = os.path.join(os.path.dirname(__file__), "..", "..", "dels_blender", "samples", "synth_room")
    data = tmp_path / "sample"
    assert fusion_cache.main(["--out", str(data), "--scene", sample, "--threads", "2"]) is None
    capsys.readouterr()
    files = sorted(os.listdir(data))
    assert files == [f"scene_{i:02d}.npz" for i in range(6)]
    z = np.load(data / files[0])
    assert z["depth"].shape == z["gt"].shape == z["image"].shape[:2] and z["cand_depth"].shape[0] == 8   # 4 sources, each its pair's and its multi-view candidate

    def score(*extra):
        assert score_propagation.main(["--data", str(data / "scene_*.npz"), "--threads", "2", *extra]) is None
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        return rows[:-1], rows[-1]

    (per_file, propagated), (per_file_filled, filled) = (score("--no-plane-fill", "--no-smoothing", "--no-edge-select"),
                                                         score("--no-smoothing", "--no-edge-select"))
    assert propagated["ca<2%"] > propagated["before_ca<2%"] + 1
    assert filled["ca<2%"] > propagated["ca<2%"] + 1
    assert all(b["ca<2%"] >= a["ca<2%"] for a, b in zip(per_file, per_file_filled))
    # and the plane smoothing after the fill (the pipeline's default) gains within 1 % and 2 % on the sample as well
    _, smoothed = score("--no-edge-select")
    assert smoothed["ca<1%"] > filled["ca<1%"] + 1 and smoothed["ca<2%"] > filled["ca<2%"]
    # and the depth-edge selection last (the default) gains within 2 % on it too
    _, selected = score()
    assert selected["ca<2%"] > smoothed["ca<2%"]
