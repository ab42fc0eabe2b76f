"""Plain configuration dataclasses passed from the CLI / Blender properties into the core."""
from __future__ import annotations

from dataclasses import dataclass, field, asdict
from typing import Optional


@dataclass
class SearchOptions:
    """DELS search parameters (the paper's, and our additions: `subpartition`, `refiner`, `second_search`,
    `multiview`)."""

    k: int = 12                                  # partitions: inner 1..k-2, outer 0 and k-1
    iterations: tuple[int, int, int] = (2, 2, 4)  # I_0, I_1, I_2 (full, half, quarter)
    eps: tuple[float, float, float] = (0.5, 1.0, 2.0)  # ε_0, ε_1, ε_2 in pixels of that level
    delta_init: float = 4.0                      # δ at the coarsest level, pixels of level 2
    # the final estimate moves from the last chosen partition's centre (the paper's Eq. 5) to the
    # probability-weighted mean of it and its neighbours: +0.9 ca<2 % on the validation split
    subpartition: bool = True
    # then the weights' sub-pixel refiner, where the file has one (architecture v4), moves it once
    # more by up to ±3 px at 0.25 px steps (models/refiner.py)
    refiner: bool = True
    # our addition: after the first round (search, fusion, propagation, plane fill) each source is searched
    # again, started per pixel at that round's depth map instead of the constant initial depth, and each
    # pixel keeps the more confident of its two estimates; then the fusion and the rest run again. About
    # doubles the search's time (MODEL.md, Session 25)
    second_search: bool = True
    # our addition: in the first round each source is searched once more with its ER-Net's correlation averaged
    # over all the sources, at the depths its samples stand for (classical MVS's multi-view cost; the deformable
    # response stays the pair's), and that candidate joins the pair's in the fusion; the second search keeps the
    # pairs (MODEL.md, Session 29)
    multiview: bool = True
    # the multi-view correlation at the ER-Net's 1/2 and 1/4 U-Net scales too, not only its top scale (each at
    # the pooled pixels' transfer, geometry.LineTransfer.pooled; MODEL.md, Session 35)
    multiview_all_scales: bool = True


ITERATION_PRESETS = {
    "paper": (2, 2, 4),    # I_0, I_1, I_2 = 2, 2, 4 as in the paper
    "fast": (1, 1, 3),     # the ablation's cheaper schedule
    "thorough": (3, 3, 6),
}


def parse_iterations(text: str) -> tuple[int, int, int]:
    """A preset name or "I0,I1,I2" (full, half, quarter resolution) -> the iterations per level."""
    if text in ITERATION_PRESETS:
        return tuple(ITERATION_PRESETS[text])
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"iterations must be a preset ({', '.join(ITERATION_PRESETS)}) or three positive "
                         f"integers I0,I1,I2, got '{text}'")
    return tuple(int(p) for p in parts)


@dataclass
class FusionOptions:
    """Per-view geometry-aware fusion and multi-view point fusion."""

    omega: float = 0.2            # confidence threshold for the candidate set N_ω
    # relative depth threshold for averaging candidates: 0.02 since session 30 (0.01 before), chosen on 48 cached
    # training fusions with the multi-view candidates (MODEL.md, Session 30)
    eta: float = 0.02
    # addition: n* in N_ω is the candidate most coherent with its own neighbourhood (fusion.
    # local_agreement) less coherence_weight · log(ΔD / D), not simply the finest ΔD (the paper's,
    # coherent=False); chosen on training scenes, see MODEL.md
    coherent: bool = True
    coherence_weight: float = 0.8
    coherence_radius: int = 14    # window (2r+1)² px ...
    coherence_step: int = 4       # ... sampled every 4 px (8 × 8 samples)
    coherence_tol: float = 0.03   # |log D - log D_centre| that counts as the same surface
    # then the weights' propagation net, where the file has one (architecture v5), corrects the
    # fused depth map from its image, confidence and neighbourhood (models/propagation.py); the
    # fused confidence stays what beta filters
    propagate: bool = True
    # then textureless regions take the plane their confident surroundings agree on (plane_fill.py,
    # our addition: the matcher has nothing to find there and the propagation does not reach across)
    plane_fill: bool = True
    # then each depth takes the plane fitted to its surface's depths around it (plane_smoothing.py, our addition:
    # averages the matches' sub-pixel noise, which short baselines turn into several per cent of depth)
    smooth: bool = True
    # then each one-colour region whose plane the sources' depths at its shadow edges agree on, and which would hide
    # none of the confident depths around it, takes that plane where its depths are more than 5 % off it
    # (weak_surface_fill.py, our addition: on a plain floor or wall the matches form a coherent wrong surface;
    # MODEL.md, Session 44)
    weak_fill: bool = True
    # then, near the map's depth edges, each pixel takes the depth its neighbours of the same colour agree on, among
    # its own and its sources' candidates (edge_selection.py, our addition: the matcher fattens the foreground into
    # the background and fills a fence's gaps with its bars; MODEL.md, Session 45)
    edge_select: bool = True
    # then, with several references, each one's map checked against its neighbours' maps warped into it: the depth
    # most of them agree on wins, averaged over those that agree (cross_view.py, our addition: the neighbours'
    # maps come from pairs the reference never matched; MODEL.md, Session 39)
    cross_view: bool = True
    cross_view_neighbours: int = 4  # other references warped into each one (the view selection's best)
    beta: float = 0.1             # confidence filter for points
    max_reproj_error: float = 1.0  # px, multi-view consistency
    max_depth_error: float = 0.01  # relative, multi-view consistency
    min_num_views: int = 2        # views (including the reference) that must agree for a fused point
    fuse_all: bool = True         # build one multi-view cloud


REFINE_MODES = ("off", "auto", "on")


@dataclass
class DelsConfig:
    num_sources: int = 6
    max_size: int = 640           # longest image side after downscaling (0 = keep)
    device: str = "auto"          # auto | cpu | cuda
    weights: Optional[str] = None  # None = the bundled weights
    depth_hint: Optional[float] = None  # initial depth when the model has no sparse points
    refs: Optional[list[str]] = None    # reference image names; None = all
    threads: int = 0              # torch CPU threads (0 = torch default)
    # re-estimate the poses against the photos first (camera_refinement; needs pycolmap): "on";
    # "auto" only where the photos' feature matches disagree with the given cameras (and skipped
    # with a warning where pycolmap is missing or the photos do not match); "off"
    refine_cameras: str = "auto"
    search: SearchOptions = field(default_factory=SearchOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)

    def to_dict(self) -> dict:
        return asdict(self)
