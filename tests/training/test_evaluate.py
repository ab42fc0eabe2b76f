"""The evaluation's β sweep scores exactly what a run at that β would give."""
import json

import numpy as np
import pytest

from dels_blender.core.config import DelsConfig, FusionOptions
from dels_blender.core.weights_io import load_weights
from training import evaluate as ev

FIGURES = ("AbsRel", "ca<1%", "ca<2%", "ca<5%", "compl", "F@1%", "F@2%")


def _cfg(scene_gts, beta):
    return DelsConfig(num_sources=2, max_size=160, device="cpu", refs=list(scene_gts)[:2],
                      fusion=FusionOptions(beta=beta, fuse_all=False))


@pytest.fixture(scope="module")
def sample():
    scene, gts = ev.load_folder(ev.SAMPLE)
    return scene, gts, load_weights(None, "cpu")


def test_a_swept_beta_equals_a_run_at_that_beta(sample):
    scene, gts, model = sample
    swept = ev.evaluate_scene(scene, gts, _cfg(gts, 0.1), model=model, betas=(0.0, 0.3))
    direct = ev.evaluate_scene(scene, gts, _cfg(gts, 0.3), model=model)
    assert set(swept["by_beta"]) == {"0", "0.3"}
    for k in FIGURES:
        assert swept["by_beta"]["0.3"][k] == pytest.approx(direct[k], abs=1e-6), k
    # the raw depth keeps every estimate; a stricter filter keeps fewer
    assert swept["by_beta"]["0"]["compl"] >= swept["compl"] >= swept["by_beta"]["0.3"]["compl"]
    assert swept["by_beta"]["0"]["compl"] > swept["by_beta"]["0.3"]["compl"]
    # each reference's own figures, whose mean is the headline figure
    assert [r["name"] for r in swept["per_view"]] == list(gts)[:2]
    assert np.mean([r["ca<2%"] for r in swept["per_view"]]) == pytest.approx(swept["ca<2%"], abs=1e-4)
    # the per-source figures do not depend on β
    assert swept["src_epi<1px"] == pytest.approx(direct["src_epi<1px"], abs=1e-9)


def test_summarize_averages_the_sweep_key_by_key():
    rows = [{"a": 1.0, "by_beta": {"0": {"a": 0.0}}}, {"a": 3.0, "by_beta": {"0": {"a": 2.0}}}]
    assert ev.summarize(rows) == {"a": 2.0, "by_beta": {"0": {"a": 1.0}}}


def test_cli_writes_the_sweep(tmp_path, sample):
    out = tmp_path / "m.json"
    ev.main(["--scene", ev.SAMPLE, "--refs", list(sample[1])[0], "--num-sources", "1", "--max-size", "160",
             "--device", "cpu", "--betas", "0,0.2", "--json", str(out)])
    rep = json.loads(out.read_text())["synth_room"]
    assert set(rep["by_beta"]) == {"0", "0.2"} and 0 < rep["compl"] <= rep["by_beta"]["0"]["compl"]


def test_per_source_calibration_figures():
    """conf_mean sits beside gamma_share: a C-Net that is 1 exactly where the error is below γ has
    the same mean as the share below γ, and an AUC of 1."""
    from types import SimpleNamespace

    import numpy as np

    H, W = 24, 32
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    T_src = np.eye(4)
    T_src[0, 3] = -0.2                                    # a sideways baseline
    gt = np.full((H, W), 2.0)
    est = gt.copy()
    est[:, :W // 4] *= 1.5                                # a quarter 1 px off (disparity 3 -> 2)
    good = np.ones((H, W), bool)
    good[:, :W // 4] = False
    vr = SimpleNamespace(K=K, cam_from_world=np.eye(4), candidates=[
        {"depth": est, "K": K, "cam_from_world": T_src, "confidence": good.astype(np.float32)}])
    (row,) = ev.per_source_metrics(vr, gt)
    assert row["gamma_share"] == pytest.approx(0.75)
    assert row["conf_mean"] == pytest.approx(row["gamma_share"])
    assert row["auc"] == pytest.approx(1.0)
    # disparity f b / z = 3 px; 2 % deeper moves the match by 3 - 3 / 1.02 px
    assert row["px_per_2%"] == pytest.approx(3 - 3 / 1.02, rel=1e-6)


def test_val_cli_reports_each_scene(tmp_path):
    out = tmp_path / "v.json"
    ev.main(["--val", "2", "--val-size", "160x128", "--num-sources", "1", "--device", "cpu", "--json", str(out)])
    rep = json.loads(out.read_text())["validation"]
    assert rep["scenes"] == 2 and len(rep["per_scene"]) == 2
    assert rep["ca<2%"] == pytest.approx(sum(r["ca<2%"] for r in rep["per_scene"]) / 2, abs=1e-4)
    assert all(r["src_px_per_2%"] > 0 for r in rep["per_scene"])
    # the split's first scene is outdoors (a third of it sky), the second has no sky: scored without
    # the sky, only the first changes
    (a, b) = rep["per_scene"]
    assert 0.1 < a["sky_share"] < 0.9 and b["sky_share"] == 0
    assert b["ca<2% without sky"] == b["ca<2%"] and a["ca<2% without sky"] != a["ca<2%"]
    assert rep["sky_share"] == pytest.approx((a["sky_share"] + b["sky_share"]) / 2, abs=1e-4)
    assert rep["without_sky"]["ca<2%"] == pytest.approx((a["ca<2% without sky"] + b["ca<2% without sky"]) / 2, abs=1e-4)
    # textured: the sky and the flat pixels both removed, so it differs from the full ground truth
    # exactly where there is sky or flat surface
    for r in (a, b):
        assert 0 <= r["flat_share"] < 1 and r["sky_share"] + r["flat_share"] <= 1
        assert (r["ca<2% textured"] == r["ca<2% without sky"]) == (r["flat_share"] == 0)
    assert "ca<2%" in rep["textured"] and rep["flat_share"] == pytest.approx((a["flat_share"] + b["flat_share"]) / 2, abs=1e-4)
    # matchable: the sky and the weak-texture surfaces removed
    for r in (a, b):
        assert 0 <= r["weak_share"] and r["sky_share"] + r["weak_share"] <= 1
        assert (r["ca<2% matchable"] == r["ca<2% without sky"]) == (r["weak_share"] == 0)
    assert "ca<2%" in rep["matchable"] and rep["weak_share"] == pytest.approx((a["weak_share"] + b["weak_share"]) / 2, abs=1e-4)
    # the cross-view consensus (the default) reconstructs each scene's 5 views and scores the first alone
    assert rep["maps"] == 5 and rep["views"] == 1
    ev.main(["--val", "1", "--val-size", "160x128", "--num-sources", "1", "--device", "cpu", "--no-cross-view",
             "--json", str(out)])
    alone = json.loads(out.read_text())["validation"]
    assert alone["maps"] == 1 and alone["views"] == 1


def test_flat_pixels_are_those_without_signal():
    import numpy as np
    rng = np.random.default_rng(0)
    img = np.full((40, 60, 3), 120, np.uint8)
    img[:, 30:] = (rng.random((40, 30, 3)) * 255).astype(np.uint8)   # right half: noise texture
    flat = ev.flat_pixels(img)
    assert flat[:, :25].all() and not flat[:, 35:].any()


def test_weak_texture_pixels_are_the_textureless_surfaces():
    """Split scene 3's ground is one colour (MODEL.md, Session 43): its pixels are weak, and in the noise-free render
    they are flat where the rest of the image is not; scene 9 has no weak texture, so none."""
    import numpy as np
    from training.synth import VALIDATION_SEEDS, make_scene
    seeds = list(VALIDATION_SEEDS)
    weak = ev.weak_texture_pixels(seeds[3], 160, 120)
    clean = make_scene(seeds[3], num_views=5, width=160, height=120, photometric=False).views[0]
    # the noise-free render is the evaluation's scene: the mask lies on its pixels
    assert np.array_equal(clean.depth, make_scene(seeds[3], num_views=5, width=160, height=120).views[0].depth)
    gt = clean.depth > 0
    assert 0.45 < weak.sum() / gt.sum() < 0.7 and not (weak & ~gt).any()
    flat = ev.flat_pixels(clean.image)
    assert flat[weak].mean() > 0.6 and flat[gt & ~weak].mean() < 0.05
    assert "weak" not in make_scene(seeds[9], num_views=5, width=160, height=120).info["textures"]
    assert not ev.weak_texture_pixels(seeds[9], 160, 120).any()


def test_a_ground_truth_subset_scores_as_that_ground_truth(sample):
    """gt_subsets scores the same run against another ground truth exactly as a run scored
    against it directly (here: the left half of every ground truth removed)."""
    import numpy as np
    scene, gts, model = sample
    half = {n: np.where(np.arange(d.shape[1]) < d.shape[1] // 2, 0, d).astype(d.dtype) for n, d in gts.items()}
    cfg = _cfg(gts, 0.1)
    both = ev.evaluate_scene(scene, gts, cfg, model=model, gt_subsets={"right_half": half})
    direct = ev.evaluate_scene(scene, half, cfg, model=model)
    for k in FIGURES:
        assert both["right_half"][k] == pytest.approx(direct[k], abs=1e-6), k
    assert both["right_half"]["ca<2%"] != both["ca<2%"]


def test_sample_cli_passes_the_search_and_keeps_the_claim(monkeypatch, tmp_path):
    """--sample --iterations, --no-second-search and --no-multiview reach the search, --paper-fusion, --no-plane-fill,
    --no-smoothing, --no-weak-fill, --no-edge-select and --no-cross-view the fusion and
    --refine-cameras the cameras, and only the default search, fusion and cameras may rewrite the shipped claim
    (sample_metrics.json); the scoring itself is replaced here, the plumbing is real."""
    from dels_blender.core.config import ITERATION_PRESETS

    seen = []

    def fake_sample(model=None, betas=(), search=None, weights=None, coherent=True, refine_cameras=None, propagate=True,
                    plane_fill=True, smooth=True, cross_view=True, weak_fill=True, edge_select=True):
        seen.append((search.iterations, coherent, refine_cameras, plane_fill) + (() if search.second_search else ("one",))
                    + (() if smooth else ("rough",)) + (() if search.multiview else ("pairs",))
                    + (() if cross_view else ("alone",)) + (() if weak_fill else ("unfilled",))
                    + (() if edge_select else ("blurred",)))
        assert propagate
        return {"ca<2%": 0.5}

    claim = tmp_path / "sample_metrics.json"
    claim.write_text("{}")
    monkeypatch.setattr(ev, "evaluate_sample", fake_sample)
    monkeypatch.setattr(ev, "SAMPLE_METRICS", str(claim))
    ev.main(["--sample", "--iterations", "fast"])
    assert seen == [(ITERATION_PRESETS["fast"], True, "auto", True)] and claim.read_text() == "{}"
    ev.main(["--sample", "--paper-fusion"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], False, "auto", True) and claim.read_text() == "{}"
    ev.main(["--sample", "--no-plane-fill"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", False) and claim.read_text() == "{}"
    ev.main(["--sample", "--no-smoothing"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "rough") and claim.read_text() == "{}"
    ev.main(["--sample", "--no-second-search"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "one") and claim.read_text() == "{}"
    ev.main(["--sample", "--no-multiview"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "pairs") and claim.read_text() == "{}"
    ev.main(["--sample", "--no-cross-view"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "alone") and claim.read_text() == "{}"
    ev.main(["--sample", "--no-weak-fill"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "unfilled") and claim.read_text() == "{}"
    ev.main(["--sample", "--no-edge-select"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True, "blurred") and claim.read_text() == "{}"
    ev.main(["--sample", "--refine-cameras"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "on", True) and claim.read_text() == "{}"
    ev.main(["--sample", "--refine-cameras", "off"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "off", True) and claim.read_text() == "{}"
    ev.main(["--sample"])
    assert seen[-1] == (ITERATION_PRESETS["paper"], True, "auto", True)
    assert json.loads(claim.read_text())["metrics"] == {"ca<2%": 0.5}


def test_summarize_averages_figures_and_leaves_names_out():
    """A scene's camera refinement report (names, (median, max) pairs) averages over scenes like the
    figures beside it."""
    rows = [{"ca<2%": 0.2, "by_beta": {"0": {"ca<2%": 0.1}},
             "camera_refinement": {"refined": ["a.png"], "points": 10, "rotation_change_deg": (0.1, 0.3)}},
            {"ca<2%": 0.4, "by_beta": {"0": {"ca<2%": 0.3}},
             "camera_refinement": {"refined": ["b.png", "c.png"], "points": 20, "rotation_change_deg": (0.3, 0.5)}}]
    got = ev.summarize(rows)
    assert got["ca<2%"] == pytest.approx(0.3) and got["by_beta"]["0"]["ca<2%"] == pytest.approx(0.2)
    assert got["camera_refinement"] == {"points": 15.0, "rotation_change_deg": [pytest.approx(0.2), pytest.approx(0.4)]}


def test_summarize_averages_a_figure_over_the_scenes_that_have_it():
    """A scene whose camera check failed (the cameras kept, with a warning) has no refinement report; the split's
    summary still averages the others' (split scenes 8-15 ended in a KeyError at the summary once)."""
    rows = [{"ca<2%": 0.2, "camera_refinement": {"points": 10}}, {"ca<2%": 0.4},
            {"ca<2%": 0.6, "camera_refinement": {"points": 30}}]
    got = ev.summarize(rows)
    assert got["ca<2%"] == pytest.approx(0.4) and got["camera_refinement"] == {"points": 20.0}
    assert ev.summarize([]) == {}


def test_validation_scenes_from_a_later_scene_continue_the_same_split():
    # --val-first lets a larger split be scored in parts: scenes 1.. are the same renders either way
    whole = [gts for _, gts in ev.validation_scenes(2, 96, 64)]
    (later,) = [gts for _, gts in ev.validation_scenes(1, 96, 64, first=1)]
    assert np.array_equal(next(iter(whole[1].values())), next(iter(later.values())))
    assert not np.array_equal(next(iter(whole[0].values())), next(iter(later.values())))
