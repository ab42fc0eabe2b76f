"""The one table of pipeline switches (core/switches.py) that the CLI, the batch script and the evaluation share."""
import argparse
import dataclasses

import pytest

from dels_blender.core.config import FusionOptions, SearchOptions
from dels_blender.core.switches import SWITCHES, add_switches, switched_off

_OPTIONS = {"search": SearchOptions, "fusion": FusionOptions}


def test_every_switch_turns_off_a_step_that_is_on_by_default():
    fields = {name: {f.name: f for f in dataclasses.fields(cls)} for name, cls in _OPTIONS.items()}
    assert len({sw.flag for sw in SWITCHES}) == len({(sw.options, sw.field) for sw in SWITCHES}) == len(SWITCHES)
    for sw in SWITCHES:
        f = fields[sw.options][sw.field]
        assert f.default is True, sw


@pytest.mark.parametrize("sw", SWITCHES, ids=lambda sw: sw.flag)
def test_a_flag_reaches_its_own_field_alone(sw):
    ap = argparse.ArgumentParser()
    add_switches(ap)
    args = ap.parse_args([sw.flag])
    other = "fusion" if sw.options == "search" else "search"
    assert switched_off(args, sw.options) == {sw.field: False}
    assert switched_off(args, other) == {}
    opts = _OPTIONS[sw.options](**switched_off(args, sw.options))
    assert getattr(opts, sw.field) is False
    # every other field keeps the default
    default = _OPTIONS[sw.options]()
    assert {k: v for k, v in dataclasses.asdict(opts).items() if k != sw.field} == \
        {k: v for k, v in dataclasses.asdict(default).items() if k != sw.field}


def test_no_flag_leaves_the_defaults_and_notes_extend_the_help():
    ap = argparse.ArgumentParser()
    add_switches(ap, notes={"--no-cross-view": "a caller's own sentence"})
    args = ap.parse_args([])
    assert SearchOptions(**switched_off(args, "search")) == SearchOptions()
    assert FusionOptions(**switched_off(args, "fusion")) == FusionOptions()
    assert "a caller's own sentence" in ap.format_help()


def test_the_cli_takes_every_switch():
    from dels_blender.core.cli import build_parser
    args = build_parser().parse_args(["reconstruct", "--colmap", "m", "--out", "o", *(sw.flag for sw in SWITCHES)])
    assert all(getattr(args, sw.dest) for sw in SWITCHES)


def test_every_preset_turns_off_switches_only():
    from dels_blender.core.switches import DEFAULT_PRESET, PRESETS, preset
    fields = {sw.field for sw in SWITCHES}
    assert len({p.name for p in PRESETS}) == len(PRESETS)
    assert preset(DEFAULT_PRESET).off == ()
    for p in PRESETS:
        assert set(p.off) <= fields, p
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        preset("nope")


def test_the_fast_preset_turns_off_the_second_search_and_the_multiview_matching_alone():
    ap = argparse.ArgumentParser()
    add_switches(ap)
    args = ap.parse_args(["--preset", "fast"])
    assert SearchOptions(**switched_off(args, "search")) == SearchOptions(second_search=False, multiview=False)
    assert FusionOptions(**switched_off(args, "fusion")) == FusionOptions()
    # the default preset is no flag at all; a flag adds to a preset
    assert switched_off(ap.parse_args(["--preset", "full"]), "search") == switched_off(ap.parse_args([]), "search") == {}
    args = ap.parse_args(["--preset", "fast", "--no-cross-view"])
    assert switched_off(args, "search") == {"second_search": False, "multiview": False}
    assert switched_off(args, "fusion") == {"cross_view": False}
    with pytest.raises(SystemExit):
        ap.parse_args(["--preset", "nope"])


def test_the_cli_takes_the_preset():
    from dels_blender.core.cli import build_parser
    args = build_parser().parse_args(["reconstruct", "--colmap", "m", "--out", "o", "--preset", "fast"])
    assert switched_off(args, "search") == {"second_search": False, "multiview": False}
