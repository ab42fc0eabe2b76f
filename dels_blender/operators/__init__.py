"""bpy operators: import cameras, solve from photos, reconstruct, depth previews, presets."""
import bpy

from . import _job, cameras, presets, preview, reconstruct

classes = (*cameras.classes, reconstruct.DELS_OT_reconstruct, *preview.classes, *presets.classes)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    _job.register()


def unregister():
    _job.unregister()
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
