"""The propagation net's data (cached fusions) and training: grows, trains alone, resumes."""
import json
import os

import numpy as np
import torch

from dels_blender.core.errors import DelsError
from dels_blender.core.models import DelsNet, ModelConfig
from dels_blender.core.weights_io import load_weights, save_weights, weights_info
from training import fusion_cache, train_propagation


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
    assert z["cand_depth"].shape[1:] == (72, 96) and 1 <= z["cand_depth"].shape[0] <= 2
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
