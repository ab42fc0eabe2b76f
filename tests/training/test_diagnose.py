"""The level diagnosis routes each level to the network or the oracle as asked."""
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
