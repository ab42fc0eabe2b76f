"""training.average: the mean of weight files of one run, written as a loadable weights file."""
import pytest
import torch

from dels_blender.core.errors import DelsError
from dels_blender.core.models import DelsNet, ModelConfig
from dels_blender.core.weights_io import load_weights, save_weights, weights_info
from training import average


def _saved(path, seed, steps, cfg=None):
    torch.manual_seed(seed)
    net = DelsNet(cfg or ModelConfig())
    # distinct BatchNorm statistics and counters, as after different numbers of steps
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.num_batches_tracked.fill_(steps)
    save_weights(net, str(path), {"er_steps": steps, "cnet_steps": steps - 5})
    return net.state_dict()


def test_the_mean_of_three_files_loads_and_keeps_the_last_counters(tmp_path):
    files = [tmp_path / f"w{i}.safetensors" for i in range(3)]
    states = [_saved(f, seed=i, steps=100 * (i + 1)) for i, f in enumerate(files)]
    out = tmp_path / "mean.safetensors"
    # given out of order, as a shell glob may list them: the latest file still decides the counters
    assert average.main(["--out", str(out)] + [str(f) for f in (files[2], files[0], files[1])]) == 0
    got = load_weights(str(out)).state_dict()
    n_float = 0
    for k, v in got.items():
        if v.is_floating_point():
            want = sum(s[k].double() for s in states) / 3
            assert torch.allclose(v.double(), want, atol=1e-6), k
            n_float += 1
        else:
            assert torch.equal(v, states[-1][k]), k   # integer counters: the last file's
    assert n_float > 50
    info = weights_info(str(out))
    assert info["averaged_er_steps"] == [100, 200, 300] and info["er_steps"] == 300


def test_files_of_different_architectures_are_refused(tmp_path, capsys):
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    _saved(a, 0, 10)
    _saved(b, 1, 20, ModelConfig(fpn_detail_width=8))
    with pytest.raises(DelsError, match="another architecture"):
        average.average_weights([str(a), str(b)])
    assert average.main(["--out", str(tmp_path / "o.safetensors"), str(a), str(b)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert not (tmp_path / "o.safetensors").exists()


def test_batchnorm_statistics_are_measured_afresh_as_the_average_over_the_batches(tmp_path):
    _saved(tmp_path / "w.safetensors", seed=3, steps=50)
    net = load_weights(str(tmp_path / "w.safetensors"))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    first = net.fpn.conv0[0][1]  # the first BatchNorm
    seen = []
    first.register_forward_pre_hook(lambda m, inp: seen.append(inp[0].double().mean(dim=(0, 2, 3))))
    average.recompute_batchnorm(net, 3, batch=2, width=64, height=48, views=2, render_scales=(1,), pool=2)
    after = net.state_dict()
    assert len(seen) == 3 and int(first.num_batches_tracked) == 3
    # momentum None while measuring: the running mean is the plain mean of the batch means
    assert torch.allclose(first.running_mean.double(), torch.stack(seen).mean(0), atol=1e-5)
    assert first.momentum == 0.1 and not net.training
    for k, v in before.items():
        if "running_" in k or "num_batches" in k:
            assert not torch.equal(v, after[k]), k
        else:
            assert torch.equal(v, after[k]), k  # the weights themselves are untouched


def test_a_runs_snapshots_average_into_one_file(tmp_path):
    from training import train
    snaps = tmp_path / "snaps"
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    train.main(["--fresh", "--steps", "4", "--snapshot-every", "2", "--snapshots", str(snaps), "--batch", "1",
                "--width", "64", "--height", "48", "--views", "2", "--pool", "1", "--render-scales", "1",
                "--weights", w, "--state", st, "--log", log])
    assert sorted(p.name for p in snaps.iterdir()) == ["step2.safetensors", "step4.safetensors"]
    assert weights_info(str(snaps / "step4.safetensors"))["er_steps"] == 4
    out = str(tmp_path / "mean.safetensors")
    assert average.main(["--out", out, str(snaps / "step2.safetensors"), str(snaps / "step4.safetensors")]) == 0
    assert weights_info(out)["averaged_er_steps"] == [2, 4]
