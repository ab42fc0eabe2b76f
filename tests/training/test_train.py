"""Training runs, saves weights + optimiser state, and resumes from them."""
import json
import os

import torch

from dels_blender.core.weights_io import load_weights, weights_info
from training import train


def test_train_resume(tmp_path):
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    common = ["--batch", "1", "--width", "64", "--height", "48", "--views", "3", "--pool", "2",
              "--weights", w, "--state", st, "--log", log, "--save-every", "1000"]
    train.main(["--fresh", "--steps", "2"] + common)
    a = load_weights(w)
    assert weights_info(w)["er_steps"] == 2
    s = torch.load(st, weights_only=True)
    assert s["step"] == 2 and "opt_er" in s
    train.main(["--steps", "10"] + common)
    b = load_weights(w)
    assert weights_info(w)["er_steps"] == 12
    changed = [k for k, v in a.state_dict().items() if v.dtype.is_floating_point and not torch.equal(v, b.state_dict()[k])]
    assert changed, "resumed training did not update the weights"
    lines = [json.loads(l) for l in open(log)]
    assert lines[-1]["step"] == 12 and "er_loss" in lines[-1]


def test_stage_schedule_is_progressive():
    assert train.stage_levels(0) == (2,)
    assert train.stage_levels(train.STAGES[1][0]) == (2, 1)
    assert train.stage_levels(10 ** 6) == (2, 1, 0)
