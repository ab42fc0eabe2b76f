"""The pipeline's steps that are on by default and a command line may switch off.

One table for the core CLI, the Blender batch script and the evaluation, so that a step's flag, its
help and the option it turns off are written once (each new step used to be added in three places).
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
    Switch("--no-cross-view", "fusion", "cross_view",
           "leave each reference's depth map as its own search and fusion made it instead of checking it against "
           "the other references' maps warped into it (the depth most of them agree on wins)"),
    Switch("--paper-fusion", "fusion", "coherent",
           "fuse each view's candidates by the finest ΔD alone (the paper's rule) instead of preferring candidates "
           "that agree with their neighbourhood"),
)


def add_switches(parser: argparse.ArgumentParser, notes: dict | None = None) -> None:
    """Add every switch to `parser`; `notes` appends a caller's own sentence to a flag's help."""
    notes = notes or {}
    for sw in SWITCHES:
        parser.add_argument(sw.flag, action="store_true", help=sw.help + (f"; {notes[sw.flag]}" if sw.flag in notes else ""))


def switched_off(args: argparse.Namespace, options: str) -> dict:
    """{field: False} for each switch of `options` ("search" or "fusion") given in `args`, to pass to
    SearchOptions / FusionOptions (whose fields default to on)."""
    return {sw.field: False for sw in SWITCHES if sw.options == options and getattr(args, sw.dest)}
