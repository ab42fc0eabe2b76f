"""The shipped weights load and reconstruct the bundled sample to the accuracy MODEL.md claims."""
import json
import os

import pytest

from dels_blender.core.weights_io import BUNDLED, load_weights, weights_info
from training.evaluate import SAMPLE, SAMPLE_METRICS, evaluate_sample


def test_shipped_weights_load_and_are_small():
    assert os.path.getsize(BUNDLED) < 20 * 1024 ** 2
    load_weights()
    info = weights_info()
    assert info["er_steps"] > 0


@pytest.mark.skipif(not os.path.isdir(SAMPLE), reason="sample scene missing")
def test_shipped_weights_reach_the_claimed_accuracy_on_the_sample():
    claimed = json.load(open(SAMPLE_METRICS))["metrics"]
    got = evaluate_sample()
    # same code, same data, same weights: only thread-count rounding differs, so a tight tolerance
    for k in ("ca<2%", "ca<5%", "ca<10%"):
        assert got[k] >= claimed[k] - 0.02, (k, got[k], claimed[k])
    assert got["AbsRel"] <= claimed["AbsRel"] * 1.1 + 0.005
