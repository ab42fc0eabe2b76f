"""The core's presets (core/switches.py PRESETS) as one click: they set the panel's switched steps."""

import bpy
from bpy.props import EnumProperty

from ..core.switches import DEFAULT_PRESET, PRESETS

_ITEMS = [(p.name, p.name.title(), p.help[0].upper() + p.help[1:]) for p in PRESETS]
_TOOLTIPS = {name: text for name, _, text in _ITEMS}


class DELS_OT_apply_preset(bpy.types.Operator):
    """Set the reconstruction's steps to a preset"""
    bl_idname = "dels.apply_preset"
    bl_label = "Apply Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: EnumProperty(name="Preset", items=_ITEMS, default=DEFAULT_PRESET)

    @classmethod
    def description(cls, context, properties):
        return _TOOLTIPS[properties.preset]

    def execute(self, context):
        context.scene.dels_settings.apply_preset(self.preset)
        return {"FINISHED"}


classes = (DELS_OT_apply_preset,)
