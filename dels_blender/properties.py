"""Scene settings (DELS_PG_settings at Scene.dels_settings), turned once into the core's config."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty

from .core.config import ITERATION_PRESETS, DelsConfig, FusionOptions, SearchOptions
from .core.switches import PRESETS, SWITCHES, preset

# each schedule with its counts in its name ("Fast (1, 1, 3)"), so that it does not read as the steps' Fast preset
_ITERATION_ITEMS = [(k, f"{k.title()} ({', '.join(map(str, v))})", f"Search iterations I0, I1, I2 = {v}")
                    for k, v in ITERATION_PRESETS.items()]


# the settings property of each core switch (core/switches.py: the option field a command line's --no-... turns off),
# so that the panel's settings and the batch script's flags reach the same options
SWITCH_SETTINGS = {"subpartition": "subpartition", "refiner": "refiner", "second_search": "second_search",
                   "multiview": "multiview", "propagate": "propagation", "plane_fill": "plane_fill",
                   "smooth": "plane_smoothing", "weak_fill": "weak_fill", "edge_select": "edge_selection",
                   "cross_view": "cross_view", "coherent": "coherent_fusion"}


class DELS_PG_settings(bpy.types.PropertyGroup):
    num_sources: IntProperty(
        name="Sources", default=6, min=1, max=32,
        description="Source views matched against each reference")
    max_size: IntProperty(
        name="Max Image Size", default=640, min=0, max=16384, subtype="PIXEL",
        description="Photos are scaled down so that their longest side is at most this (0: keep)")
    iterations: EnumProperty(
        name="Iterations", items=_ITERATION_ITEMS,
        default="paper" if "paper" in ITERATION_PRESETS else _ITERATION_ITEMS[0][0],
        description="How many DELS search iterations run at each pyramid level")
    subpartition: BoolProperty(
        name="Sub-pixel Refinement", default=True,
        description="Refine each depth inside the last search partition (probability-weighted); "
                    "off: the partition's centre, the paper's estimate")
    refiner: BoolProperty(
        name="Learned Refiner", default=True,
        description="Let the weights' sub-pixel refiner move each depth once more after the search "
                    "(where the weights have one); off: the search's own estimate")
    second_search: BoolProperty(
        name="Second Search", default=True,
        description="Search each source again, started at each pixel from the first depth map, and keep each "
                    "pixel's more confident estimate (about twice the search time); off: one search from a constant depth")
    multiview: BoolProperty(
        name="Multi-View Matching", default=True,
        description="In the first search, also match each pixel against all its source photos at once, a second "
                    "candidate per source for the fusion (about twice the search time); off: each source photo "
                    "alone, as the paper does")
    propagation: BoolProperty(
        name="Learned Propagation", default=True,
        description="Let the weights' propagation net correct each view's fused depth from its neighbourhood "
                    "(where the weights have one); off: the fused depth as the search left it")
    plane_fill: BoolProperty(
        name="Fill Flat Regions", default=True,
        description="Where the confidence filter would drop the depth of a textureless region (a plain wall, "
                    "a floor), give it the plane the region's confident surroundings agree on; off: drop it")
    plane_smoothing: BoolProperty(
        name="Smooth Surfaces", default=True,
        description="Give each depth the plane fitted to the depths around it on the same surface, which averages "
                    "the matches' noise and keeps edges; off: each depth as the fill left it")
    weak_fill: BoolProperty(
        name="Fill Weak Surfaces", default=True,
        description="Give a one-colour surface (a plain floor or wall) the plane its shadow edges' depths agree "
                    "on, where that plane hides nothing in front of it; off: its depths as the matches left them")
    edge_selection: BoolProperty(
        name="Sharpen Depth Edges", default=True,
        description="Next to a depth edge, give each pixel the depth its neighbours of the same colour agree on, "
                    "among its own and its source photos' estimates (the matcher blurs depth across edges and "
                    "fills the gaps of fences); off: the depths as the fills left them")
    cross_view: BoolProperty(
        name="Cross-View Consensus", default=True,
        description="Check each view's depth against the other reconstructed views' depths seen from it: the "
                    "depth most of them agree on wins (needs several reference views); off: each view's own")
    coherent_fusion: BoolProperty(
        name="Coherent Fusion", default=True,
        description="Of each view's per-source depths prefer those that agree with their neighbourhood; "
                    "off: the finest depth partition alone, the paper's rule")
    refine_cameras: EnumProperty(
        name="Refine Cameras", default="AUTO",
        items=[("AUTO", "Auto", "Refine where the photos' feature matches disagree with the cameras by more "
                                "than a pixel (a check of a few seconds; skipped without pycolmap)"),
               ("ON", "On", "Always re-estimate the camera poses against the photos first"),
               ("OFF", "Off", "Use the cameras as given")],
        description="Re-estimate the camera poses against the photos first (SIFT features and bundle "
                    "adjustment, with pycolmap), for cameras from a tracker, a phone or another program "
                    "that disagree with the pixels; the camera objects themselves are not changed")
    beta: FloatProperty(
        name="Confidence Filter (β)", default=0.1, min=0.0, max=1.0,
        description="Depth with a confidence below this is dropped")
    output: EnumProperty(
        name="Output",
        items=[("POINTS", "Points", "A coloured point object per reference camera"),
               ("MESH", "Mesh", "A textured mesh per reference camera"),
               ("BOTH", "Both", "Points and mesh")],
        default="POINTS")
    fuse_all: BoolProperty(
        name="Fuse All Views", default=True,
        description="Also build one multi-view consistent point cloud from all references")
    device: EnumProperty(
        name="Device",
        items=[("PREFS", "Preferences", "Use the device chosen in the add-on preferences"),
               ("auto", "Auto", "CUDA when available, else CPU"),
               ("cpu", "CPU", ""), ("cuda", "CUDA", "")],
        default="PREFS", description="Where the network runs")
    use_all_cameras: BoolProperty(
        name="All Cameras", default=False,
        description="Reconstruct every camera with a photo, not only the selected ones")
    max_rel_jump: FloatProperty(
        name="Cut Jumps", default=0.05, min=0.0, max=1.0, subtype="FACTOR",
        description="Mesh triangles whose corner depths differ by more than this (relative) are cut")
    point_size: FloatProperty(
        name="Point Size", default=1.0, min=0.01, max=100.0,
        description="Point radius in pixels of the reference view (scaled by depth)")

    def to_config(self, prefs=None, refs=None) -> DelsConfig:
        """The core config for these settings (and the add-on preferences, when given)."""
        device = self.device
        if device == "PREFS":
            device = prefs.device if prefs is not None else "auto"
        weights = (bpy.path.abspath(prefs.weights_path) if prefs is not None and prefs.weights_path
                   else None)
        return DelsConfig(
            num_sources=self.num_sources,
            max_size=self.max_size,
            device=device,
            weights=weights,
            refs=list(refs) if refs is not None else None,
            threads=prefs.threads if prefs is not None else 0,
            refine_cameras=self.refine_cameras.lower(),
            search=SearchOptions(iterations=tuple(ITERATION_PRESETS[self.iterations]), **self._switches("search")),
            fusion=FusionOptions(beta=round(float(self.beta), 6), fuse_all=self.fuse_all, **self._switches("fusion")),
        )

    def apply_preset(self, name: str) -> None:
        """Every switched step on, except those the core preset `name` (core/switches.py PRESETS) turns off."""
        off = preset(name).off
        for sw in SWITCHES:
            setattr(self, SWITCH_SETTINGS[sw.field], sw.field not in off)

    def preset_name(self) -> str:
        """The core preset whose steps these settings have, "" where they match none (a step switched by hand)."""
        off = {sw.field for sw in SWITCHES if not getattr(self, SWITCH_SETTINGS[sw.field])}
        return next((p.name for p in PRESETS if off == set(p.off)), "")

    def _switches(self, options: str) -> dict:
        """The switchable steps of `options` ("search" or "fusion") as these settings have them."""
        return {sw.field: bool(getattr(self, SWITCH_SETTINGS[sw.field])) for sw in SWITCHES if sw.options == options}


classes = (DELS_PG_settings,)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.dels_settings = bpy.props.PointerProperty(type=DELS_PG_settings)


def unregister():
    del bpy.types.Scene.dels_settings
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
