"""The pipeline's steps that are on by default and a command line may switch off, and the presets: named
sets of them for a measured trade of time against accuracy.

One table for the core CLI, the Blender batch script and the evaluation, so that a step's flag, its
help and the option it turns off are written once (each new step used to be added in three places).
The Blender panel's preset buttons read PRESETS too.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass


@dataclass(frozen=True)
class Switch:
    flag: str      # the command-line flag that turns the step off
    options: str   # which options it belongs to: "search" (SearchOptions) or "fusion" (FusionOptions)
    field: str     # the options' field the flag sets to False
    help: str

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


SWITCHES = (
    Switch("--no-subpartition", "search", "subpartition",
           "report the last partition's centre (the paper's estimate) instead of refining inside it"),
    Switch("--no-refiner", "search", "refiner",
           "leave out the weights' learned sub-pixel refiner (where the file has one): the search's own estimate"),
    Switch("--no-second-search", "search", "second_search",
           "search each source once, from the constant initial depth, instead of searching it again from the "
           "first depth map and keeping each pixel's more confident estimate (about half the time)"),
    Switch("--no-multiview", "search", "multiview",
           "search each source once in the first round, on its pair alone (the paper's), instead of also with the "
           "correlation averaged over all the reference's sources (two candidates per source)"),
    Switch("--no-propagation", "fusion", "propagate",
           "leave out the weights' learned propagation net (where the file has one): the fused depth as the search "
           "and fusion left it"),
    Switch("--no-plane-fill", "fusion", "plane_fill",
           "leave textureless regions as the search and propagation left them instead of giving the depths the "
           "β filter would drop there the plane their confident surroundings agree on"),
    Switch("--no-smoothing", "fusion", "smooth",
           "leave each depth as the fill left it instead of giving it the plane fitted to its surface's depths "
           "around it (which averages the matches' noise)"),
    Switch("--no-weak-fill", "fusion", "weak_fill",
           "leave one-colour surfaces (a plain floor or wall) as the matches left them instead of giving them the "
           "plane their shadow edges' depths agree on where it hides nothing around them"),
    Switch("--no-edge-select", "fusion", "edge_select",
           "leave the pixels next to depth edges as the fills left them instead of giving each the depth, among its "
           "own and its sources' candidates, that its neighbours of the same colour agree on"),
    Switch("--no-cross-view", "fusion", "cross_view",
           "leave each reference's depth map as its own search and fusion made it instead of checking it against "
           "the other references' maps warped into it (the depth most of them agree on wins)"),
    Switch("--paper-fusion", "fusion", "coherent",
           "fuse each view's candidates by the finest ΔD alone (the paper's rule) instead of preferring candidates "
           "that agree with their neighbourhood"),
)


@dataclass(frozen=True)
class Preset:
    name: str
    off: tuple[str, ...]   # the switches' fields it turns off; every other switched step stays on
    help: str


# the two steps that make most of a map's time (MODEL.md, Sessions 41-42; 2 CPU threads, 640x480): split scenes 0-7
# within 2 % 62.0 in 59.2 s per map with every step, 59.5 in 16.8 s without them; sun3d_room 28.4 in 60.6 s, 28.0
# in 19.3 s. Without the multi-view matching alone (scenes 0-3): 54.1 in 30.8 s against 55.7 and 52.6, and on sun3d
# 27.8 in 32.9 s, so no preset of its own
PRESETS = (
    Preset("full", (), "every step (the pipeline's default)"),
    Preset("fast", ("second_search", "multiview"),
           "without the second search and the multi-view matching: about 3 times as fast, a few points less "
           "accurate"),
)
DEFAULT_PRESET = "full"


def preset(name: str) -> Preset:
    for p in PRESETS:
        if p.name == name:
            return p
    raise ValueError(f"unknown preset '{name}' ({', '.join(p.name for p in PRESETS)})")


def add_switches(parser: argparse.ArgumentParser, notes: dict | None = None,
                 preset_default: str | None = DEFAULT_PRESET) -> None:
    """Add every switch and the --preset choice to `parser`; `notes` appends a caller's own sentence to a flag's
    help. preset_default None: no preset unless one is given (the batch script, which leaves an opened file's
    settings as they are unless told)."""
    notes = notes or {}
    parser.add_argument("--preset", choices=[p.name for p in PRESETS], default=preset_default,
                        help="; ".join(f"{p.name}: {p.help}" for p in PRESETS) + ". The --no-... flags turn off "
                             "further steps" + ("" if preset_default else "; without --preset every step stays as "
                                                "the settings have it"))
    for sw in SWITCHES:
        parser.add_argument(sw.flag, action="store_true", help=sw.help + (f"; {notes[sw.flag]}" if sw.flag in notes else ""))


def fields_off(args: argparse.Namespace) -> set[str]:
    """The switches' fields that `args` turns off: its preset's and its flags'."""
    return set(preset(getattr(args, "preset", None) or DEFAULT_PRESET).off) | {sw.field for sw in SWITCHES
                                                                        if getattr(args, sw.dest)}


def switched_off(args: argparse.Namespace, options: str) -> dict:
    """{field: False} for each switch of `options` ("search" or "fusion") that `args` turns off (fields_off), to
    pass to SearchOptions / FusionOptions (whose fields default to on)."""
    off = fields_off(args)
    return {sw.field: False for sw in SWITCHES if sw.options == options and sw.field in off}
