"""The level diagnosis routes each level to the network or the oracle as asked."""
import pytest
import torch

from dels_blender.core.config import SearchOptions
from dels_blender.core.models import DelsNet
from training.diagnose import RUNS, diagnose
from training.evaluate import validation_scenes


def test_oracle_bounds_an_untrained_network():
    torch.manual_seed(0)
    net = DelsNet().eval()
    rep = diagnose(net, validation_scenes(1, 160, 128), 1, SearchOptions())
    ca = rep["ca<2% per source"]
    assert set(ca) == set(RUNS) and rep["pairs"] == 1
    assert all(0.0 <= v <= 1.0 for v in ca.values())
    # at 160x128 a perfect classifier gets ~0.3 (2 % is sub-pixel there), an untrained network ~0
    assert ca["oracle"] > 0.2 and ca["oracle"] > ca["network"] + 0.15
    assert ca["oracle@1+0"] > ca["network"] + 0.1
    lv = rep["network accuracy on inner truths (level.iteration)"]
    assert {k.split(".")[0] for k in lv} == {"0", "1", "2"}
    assert all(0.0 <= v["exact"] <= v["within 1"] <= 1.0 for v in lv.values())


def test_a_scene_folder_is_diagnosed_at_the_asked_size(tmp_path):
    """--scene: the bundled sample's first reference, processed at 160 px as the pipeline would, with
    its ground truth taken to that size; the shipped weights and the oracle both decide."""
    import json
    from training import diagnose as diag
    from training.evaluate import SAMPLE
    out = tmp_path / "d.json"
    diag.main(["--scene", SAMPLE, "--refs", "1", "--sources", "1", "--max-size", "160", "--json", str(out)])
    rep = json.loads(out.read_text())
    ca = rep["ca<2% per source"]
    assert rep["pairs"] == 1 and set(ca) == set(RUNS)
    assert ca["oracle"] > 0.2 and ca["oracle"] >= ca["network"]
    active = rep["network accuracy on inner truths (level.iteration)"]["0.0"]["active"]
    assert 0 < active <= 160 * 120


def test_camera_error_costs_the_network_pixels():
    """With the true camera the curve is the diagnosis' network run; a camera turned by 8 px at
    160x128 (5 % of the width) leaves the shipped network far fewer pixels within 2 %."""
    from dels_blender.core.weights_io import load_weights
    from training.diagnose import camera_error_curve
    net = load_weights(None, "cpu")
    rep = camera_error_curve(net, validation_scenes(1, 160, 128), 1, (0, 8), SearchOptions())
    ca = rep["ca<2% per source at camera error (px)"]
    assert rep["pairs"] == 1 and set(ca) == {"0", "8"}
    base = diagnose(net, validation_scenes(1, 160, 128), 1, SearchOptions())["ca<2% per source"]["network"]
    assert ca["0"] == base
    assert ca["8"] < 0.5 * ca["0"]
    # against the match the true camera changes nothing; the turned one is judged where its line
    # puts the true match
    match = rep["ca<2% of the match per source at camera error (px)"]
    assert match["0"] == pytest.approx(ca["0"], abs=1e-3) and 0.0 <= match["8"] <= 1.0
