"""Training runs, saves weights + optimiser state, and resumes from them."""
import json
import os

import torch

from dels_blender.core.models import ARCH_VERSION
from dels_blender.core.weights_io import load_weights, weights_info
from training import train


def _tiny_run(tmp_path):
    """Paths and the common options of a tiny training run (2 pairs of 64x48 views per step)."""
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    return w, st, log, ["--batch", "2", "--width", "64", "--height", "48", "--views", "2", "--pool", "2",
                        "--render-scales", "1", "--weights", w, "--state", st, "--log", log]


def test_train_resume(tmp_path):
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    # two scenes: one at the training size, one rendered at twice it (cropped reference, whole source)
    common = ["--batch", "2", "--width", "64", "--height", "48", "--views", "3", "--pool", "3",
              "--render-scales", "1,2", "--pose-noise", "2", "--weights", w, "--state", st, "--log", log, "--save-every", "1000"]
    train.main(["--fresh", "--steps", "2"] + common)
    a = load_weights(w)
    assert weights_info(w)["er_steps"] == 2
    s = torch.load(st, weights_only=True)
    assert s["step"] == 2 and "opt_er" in s
    # resumed with the scenes rendered in a worker process (the GPU recipe's pool)
    train.main(["--steps", "10", "--workers", "1", "--refresh-every", "1", "--refresh-scenes", "2"] + common)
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


def test_grown_detail_branch_computes_the_same_and_learns():
    from dels_blender.core.models import DelsNet, ModelConfig
    torch.manual_seed(0)
    old = DelsNet(ModelConfig(fpn_detail_width=0, version=2)).eval()
    grown = train.grow_detail(old, 16).eval()
    assert grown.cfg.fpn_detail_width == 16 and grown.cfg.version == 3 and grown.fpn.detail is not None
    img = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        for a, b in zip(old.fpn(img), grown.fpn(img)):
            assert torch.equal(a, b)
    # the zero last layer still gets a gradient, so the branch starts learning at once
    grown.train()
    grown.fpn(img)[0].square().sum().backward()
    assert grown.fpn.detail[-1].weight.grad.abs().sum() > 0


def test_adam_state_follows_parameters_by_name():
    from dels_blender.core.models import DelsNet, ModelConfig
    torch.manual_seed(0)
    old = DelsNet(ModelConfig(fpn_detail_width=0, version=2))
    opt = torch.optim.Adam([p for n, p in old.named_parameters() if not n.startswith("cnet.")], lr=1e-3)
    old.fpn(torch.rand(2, 3, 32, 32))[0].sum().backward()
    opt.step()
    old_names = train.er_parameter_names(old)
    grown = train.grow_detail(old, 8)
    new_names = train.er_parameter_names(grown)
    assert len(new_names) > len(old_names)
    remapped = train.remap_adam_state(opt.state_dict(), old_names, new_names)
    opt2 = torch.optim.Adam([p for n, p in grown.named_parameters() if not n.startswith("cnet.")], lr=1e-3)
    opt2.load_state_dict(remapped)
    saved = opt.state_dict()["state"]
    for i, name in enumerate(old_names):
        j = new_names.index(name)
        if i in saved:
            assert torch.equal(opt2.state_dict()["state"][j]["exp_avg"], saved[i]["exp_avg"]), name
    assert not any(new_names[j].startswith("fpn.detail.") for j in remapped["state"])


def test_resume_grows_a_version_2_file(tmp_path):
    from dels_blender.core.models import DelsNet, ModelConfig
    from dels_blender.core.weights_io import save_weights
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    torch.manual_seed(0)
    save_weights(DelsNet(ModelConfig(fpn_detail_width=0, version=2)), w)
    assert load_weights(w).fpn.detail is None          # version-2 files still load
    common = ["--batch", "1", "--width", "64", "--height", "48", "--views", "3", "--pool", "2",
              "--weights", w, "--state", st, "--log", log, "--save-every", "1000"]
    train.main(["--steps", "1", "--grow-detail", "16"] + common)
    net = load_weights(w)
    assert net.cfg.version == 3 and net.cfg.fpn_detail_width == 16
    train.main(["--steps", "1", "--grow-detail", "16"] + common)   # already grown: resumes as is
    assert load_weights(w).cfg.fpn_detail_width == 16


def test_iterations_reach_the_training_search(tmp_path, monkeypatch):
    """--iterations sets the search the ER-Net is trained under (e.g. a third level-0 iteration)."""
    seen = []
    real = train.estimate_depth

    def spy(net, ref, src, lines, opts, **kw):
        seen.append(opts.iterations)
        return real(net, ref, src, lines, opts, **kw)

    monkeypatch.setattr(train, "estimate_depth", spy)
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    train.main(["--fresh", "--steps", "1", "--batch", "1", "--width", "64", "--height", "48", "--views", "2",
                "--pool", "1", "--render-scales", "1", "--iterations", "3,2,4",
                "--weights", w, "--state", st, "--log", log])
    assert seen == [(3, 2, 4)]


def test_cnet_only_leaves_the_er_net_untouched(tmp_path):
    """--cnet-only changes the C-Net and nothing else, BatchNorm running statistics included."""
    w, st, log, common = _tiny_run(tmp_path)
    train.main(["--fresh", "--steps", "1"] + common)
    a = load_weights(w).state_dict()
    train.main(["--cnet-only", "--steps", "3"] + common)
    b = load_weights(w).state_dict()
    moved = {k for k in a if a[k].dtype.is_floating_point and not torch.equal(a[k], b[k])}
    assert moved and all(k.startswith("cnet.") for k in moved), sorted(moved)[:5]


def test_a_bad_iterations_option_is_a_one_line_usage_error(capsys):
    import pytest
    with pytest.raises(SystemExit) as e:
        train.main(["--iterations", "3,2", "--steps", "1"])
    assert e.value.code == 2 and "--iterations" in capsys.readouterr().err


def test_a_stop_signal_finishes_the_step_and_saves(tmp_path, monkeypatch):
    """SIGTERM mid-run (how a run is stopped by hand): the step in flight completes, weights and
    optimiser state of that step are saved, main returns, and the caller's handler is back."""
    import signal
    w, st, log = str(tmp_path / "w.safetensors"), str(tmp_path / "state.pt"), str(tmp_path / "log.jsonl")
    real_step, calls = train.train_step, []

    def step_then_signal(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)   # arrives while step 2 runs
        return real_step(*a, **k)

    monkeypatch.setattr(train, "train_step", step_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    train.main(["--fresh", "--steps", "1000", "--batch", "1", "--width", "64", "--height", "48", "--views", "2",
                "--pool", "2", "--weights", w, "--state", st, "--log", log, "--save-every", "1000"])
    assert len(calls) == 2
    assert weights_info(w)["er_steps"] == 2
    assert torch.load(st, weights_only=True)["step"] == 2
    assert signal.getsignal(signal.SIGTERM) is before


def test_the_defaults_are_the_model_cards_resume_recipe():
    """`python -m training.train --minutes N` alone continues the shipped run as MODEL.md says it
    was trained: its resume line sets nothing the defaults do not already set."""
    import re
    import shlex
    card = open(os.path.join(os.path.dirname(train.BUNDLED), "MODEL.md")).read()
    line = re.search(r"^Resume: `python -m training\.train ([^`]*)`", card, re.M).group(1)
    resume = vars(train.build_parser().parse_args(shlex.split(line)))
    defaults = vars(train.build_parser().parse_args(["--minutes", str(resume["minutes"])]))
    assert resume == defaults


def test_refiner_only_grows_and_trains_the_refiner_alone(tmp_path, capsys):
    """--grow-refiner adds the sub-pixel refiner (architecture v4) and --refiner-only trains it and
    nothing else, BatchNorm running statistics included; its optimiser state resumes."""
    w, st, log, common = _tiny_run(tmp_path)
    train.main(["--fresh", "--steps", "1"] + common)
    assert train.main(["--refiner-only", "--steps", "1"] + common) == 2      # no refiner to train
    assert "--grow-refiner" in capsys.readouterr().err
    a = load_weights(w).state_dict()
    train.main(["--refiner-only", "--grow-refiner", "8", "--steps", "3"] + common)
    net = load_weights(w)
    assert net.cfg.version == ARCH_VERSION and net.cfg.refiner_width == 8   # a fresh file is the current version
    b = net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), "a frozen part moved"
    assert weights_info(w)["refiner_steps"] == 3 and weights_info(w)["er_steps"] == 1
    s = torch.load(st, weights_only=True)
    assert "opt_r" in s and s["refiner_step"] == 3
    train.main(["--refiner-only", "--steps", "10"] + common)   # 10 steps: one log line
    c = load_weights(w).state_dict()
    assert any(not torch.equal(b[k], c[k]) for k in b if k.startswith("refiner.")), "resumed run did not train"
    last = json.loads(open(log).read().splitlines()[-1])
    assert last["refiner_step"] == 13 and "r_loss" in last and "epi<q_after" in last
    # training the ER-Net afterwards leaves the refiner alone
    train.main(["--steps", "1"] + common)
    d = load_weights(w).state_dict()
    assert all(torch.equal(c[k], d[k]) for k in c if k.startswith("refiner."))


def test_second_search_only_grows_and_trains_the_second_search_s_nets_alone(tmp_path):
    """--second-search-only adds the second search's own ER-Nets and C-Net (architecture v8) as copies
    of the first's, trains them on per-pixel starts and nothing else, and resumes their optimiser."""
    w, st, log, common = _tiny_run(tmp_path)
    train.main(["--fresh", "--steps", "1"] + common)
    a = load_weights(w).state_dict()
    train.main(["--second-search-only", "--steps", "2"] + common)
    net = load_weights(w)
    assert net.cfg.second_search_nets and net.cfg.version == 8
    b = net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), "a frozen part moved"
    moved = [k for k in b if k.startswith(("ernets_again.", "cnet_again."))
             and not torch.equal(b[k], a[k.replace("ernets_again.", "ernets.").replace("cnet_again.", "cnet.")])]
    assert any(k.startswith("ernets_again.") for k in moved) and any(k.startswith("cnet_again.") for k in moved)
    info = weights_info(w)
    assert info["second_search_steps"] == 2 and info["er_steps"] == 1
    s = torch.load(st, weights_only=True)
    assert "opt_a" in s and s["second_search_step"] == 2
    train.main(["--second-search-only", "--steps", "10"] + common)   # resumed: one log line
    last = json.loads(open(log).read().splitlines()[-1])
    assert last["second_search_step"] == 12 and "er_loss" in last and "c_loss" in last
    # training the ER-Net afterwards leaves them alone and keeps their count
    c = load_weights(w).state_dict()
    train.main(["--steps", "1"] + common)
    d = load_weights(w).state_dict()
    assert all(torch.equal(c[k], d[k]) for k in c if k.startswith(("ernets_again.", "cnet_again.")))
    assert weights_info(w)["second_search_steps"] == 12
