"""Shared helpers for the Blender tests (the same under pytest + bpy and inside Blender)."""
from __future__ import annotations

import contextlib
import os
import sys
import unittest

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


def import_synth(tmp_path, **kw):
    from dels_blender.samples import synthetic as synth
    d = synth.make_scene(str(tmp_path / "synth"), **kw)
    bpy.ops.dels.import_colmap(directory=d["sparse"], image_directory=d["images"])
    return d


def random_weights(tmp_path) -> str:
    """The bundled weights when present, else a randomly initialised network file."""
    from dels_blender.core import weights_io
    if os.path.isfile(weights_io.BUNDLED):
        return weights_io.BUNDLED
    import torch
    from dels_blender.core.models import DelsNet, ModelConfig
    torch.manual_seed(0)
    path = str(tmp_path / "random.safetensors")
    weights_io.save_weights(DelsNet(ModelConfig()), path)
    return path
