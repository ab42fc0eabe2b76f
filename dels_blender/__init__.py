"""DELS-MVS for Blender: deep multi-view stereo from photos to points and meshes.

The package is a Blender extension and a plain Python package at once: `dels_blender.core` is
pure numpy/torch and never imports bpy; this file only registers the Blender side, lazily, so
that `import dels_blender.core` works without Blender.
"""

_MODULES = ("preferences", "properties", "operators", "panels")


def _modules():
    import importlib
    return [importlib.import_module(f".{name}", __package__) for name in _MODULES]


def register():
    for mod in _modules():
        mod.register()


def unregister():
    for mod in reversed(_modules()):
        mod.unregister()
