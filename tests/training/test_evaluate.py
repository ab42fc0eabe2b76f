"""The evaluation's β sweep scores exactly what a run at that β would give."""
import json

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
