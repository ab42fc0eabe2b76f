"""Shared helpers for the Blender tests (the same under pytest + bpy and inside Blender)."""
from __future__ import annotations

import contextlib
import os
import sys
import unittest

import numpy as np
import bpy

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

ADDON = "dels_blender"
SkipTest = unittest.SkipTest


def skip(reason: str):
    raise SkipTest(reason)


def in_real_blender() -> bool:
    """True inside a Blender binary, False under the PyPI bpy module."""
    return bool(bpy.app.binary_path)


def enable():
    import addon_utils
    bpy.context.preferences.use_preferences_save = False
    if ADDON not in bpy.context.preferences.addons:
        mod = addon_utils.enable(ADDON, default_set=True, handle_error=_raise)
        assert mod is not None, "add-on did not enable"
    return sys.modules[ADDON]


def disable():
    import addon_utils
    if ADDON in bpy.context.preferences.addons:
        addon_utils.disable(ADDON, default_set=True, handle_error=_raise)


def _raise(ex):
    raise ex


def fresh():
    """An empty scene with the add-on enabled and default settings."""
    enable()
    bpy.ops.wm.read_homefile(use_empty=True)
    enable()
    prefs = bpy.context.preferences.addons[ADDON].preferences
    prefs.device = "cpu"
    prefs.threads = 1
    prefs.weights_path = ""
    from dels_blender import deps
    deps.SIMULATE_MISSING.clear()
    return bpy.context.scene


def snapshot() -> dict:
    """Names of every data-block and the camera custom properties (to compare scene states)."""
    out = {}
    for attr in ("objects", "meshes", "collections", "images", "materials", "node_groups",
                 "cameras"):
        out[attr] = sorted(x.name for x in getattr(bpy.data, attr))
    out["camera_props"] = sorted((o.name, k, str(o[k])) for o in bpy.data.objects
                                 if o.type == "CAMERA" for k in o.keys())
    out["bg"] = sorted((o.name, str([b.image.name if b.image else None for b in o.data.background_images]))
                       for o in bpy.data.objects if o.type == "CAMERA")
    out["selected"] = sorted(o.name for o in bpy.context.selected_objects)
    return out


@contextlib.contextmanager
def expect_error(fragment: str):
    """bpy.ops raises RuntimeError for an operator that reports an error; check its one line."""
    try:
        yield
    except RuntimeError as e:
        msg = str(e)
        assert fragment.lower() in msg.lower(), f"expected '{fragment}' in: {msg}"
        assert "Traceback" not in msg, msg
        lines = [l for l in msg.strip().splitlines() if l.strip()]
        assert len(lines) == 1, f"report is not one line: {msg!r}"
    else:
        raise AssertionError(f"expected an error report containing '{fragment}'")


def select_only(names):
    for o in bpy.context.scene.objects:
        o.select_set(o.name in names)
    if names:
        bpy.context.view_layer.objects.active = bpy.context.scene.objects[names[0]]


# the scenes of the Blender tests come from the project's one generator, training/synth.py
SCENE_SEED = 10_000_127          # the bundled sample's scene (a room), at test sizes
SAMPLE = os.path.join(ROOT, "dels_blender", "samples", "synth_room")
# photos that pycolmap solves reliably (all 5 registered): clean images, wide baselines
SOLVABLE = dict(seed=10_000_079, views=5, W=320, H=240, photometric=False, baseline_range=(0.25, 0.6))


def synth_scene(root, seed=SCENE_SEED, views=4, W=96, H=72, points=300, distorted=False, **kw):
    """A training.synth scene written as a COLMAP text model: root/images/view_00N.png and
    root/sparse/. Returns a description: names, cams [(K, cam_from_world)], points (the sparse
    points, in points3D.txt order), W, H and the SynthScene itself (exact depth)."""
    from training import synth
    root = str(root)
    scene = synth.make_scene(seed, views, W, H, **kw)
    synth.write_scene_colmap(scene, root, num_points=points)
    sparse = os.path.join(root, "sparse")
    if distorted:
        # the same cameras as OPENCV with a tiny distortion: not pinhole, so the import goes
        # through pycolmap's undistortion, which must give (nearly) the same pinhole cameras back
        path = os.path.join(sparse, "cameras.txt")
        lines = []
        for line in open(path):
            tok = line.split()
            if tok and not line.startswith("#") and tok[1] == "PINHOLE":
                line = " ".join([tok[0], "OPENCV", *tok[2:], "0.0005", "0", "0", "0"]) + "\n"
            lines.append(line)
        open(path, "w").writelines(lines)
    pts = [[float(x) for x in line.split()[1:4]] for line in open(os.path.join(sparse, "points3D.txt"))
           if line.strip() and not line.startswith("#")]
    return dict(root=root, images=os.path.join(root, "images"), sparse=sparse,
                names=[v.name for v in scene.views], cams=[(v.K, v.cam_from_world) for v in scene.views],
                points=np.array(pts).reshape(-1, 3), W=W, H=H, scene=scene)


def import_synth(tmp_path, **kw):
    """synth_scene() imported with dels.import_colmap."""
    d = synth_scene(tmp_path / "synth", **kw)
    bpy.ops.dels.import_colmap(directory=d["sparse"], image_directory=d["images"])
    return d


_WEIGHTS = {}


def random_weights() -> str:
    """A fixed random-weights file of the shipped architecture (torch.manual_seed(0)), made once
    per process: the tests run the real network, independent of the trained weights."""
    path = _WEIGHTS.get("path")
    if path is None or not os.path.isfile(path):
        import tempfile
        import torch
        from dels_blender.core import weights_io
        from dels_blender.core.models import DelsNet
        state = torch.random.get_rng_state()
        torch.manual_seed(0)
        net = DelsNet()
        torch.random.set_rng_state(state)
        import atexit
        import shutil
        folder = tempfile.mkdtemp(prefix="dels_test_weights_")
        atexit.register(shutil.rmtree, folder, True)
        path = os.path.join(folder, "random.safetensors")
        weights_io.save_weights(net, path)
        _WEIGHTS["path"] = path
    return path


def fast_core(scene, sources=1, max_size=64, prefs_module=ADDON):
    """Real core, tiny work: random test weights, max_size px, `sources` sources, the fast
    iteration schedule, CPU with one thread."""
    prefs = bpy.context.preferences.addons[prefs_module].preferences
    prefs.weights_path = random_weights()
    prefs.device, prefs.threads = "cpu", 1
    s = scene.dels_settings
    s.max_size, s.num_sources, s.iterations = max_size, sources, "fast"
    return s


def summary(coll) -> dict:
    """The core's summary of the run that made a result collection (config, sources, sizes)."""
    import json
    return json.loads(coll["dels_summary"])
