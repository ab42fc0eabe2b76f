"""Depth previews: a camera's depth/confidence as its background; open images in the Image Editor."""

import bpy
from bpy.props import EnumProperty, StringProperty

from ..bridge import camera as bcam
from .reconstruct import PROP_CONF, PROP_DEPTH, PROP_PHOTO


def active_camera(context):
    obj = context.active_object
    if obj is not None and obj.type == "CAMERA":
        return obj
    return context.scene.camera


class DELS_OT_show_depth(bpy.types.Operator):
    """Show the active camera's depth map (or confidence, or the photo again) as its background"""
    bl_idname = "dels.show_depth"
    bl_label = "Show Depth"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(name="Show", items=[("DEPTH", "Depth", "The colourised depth map"),
                                           ("CONFIDENCE", "Confidence", "The confidence map"),
                                           ("PHOTO", "Photo", "The original photo")],
                       default="DEPTH")

    @classmethod
    def poll(cls, context):
        cam = active_camera(context)
        if cam is None:
            cls.poll_message_set("No active camera")
            return False
        if PROP_DEPTH not in cam:
            cls.poll_message_set(f"Camera '{cam.name}' has no depth map yet: run Reconstruct")
            return False
        return True

    def execute(self, context):
        cam = active_camera(context)
        if cam is None:
            self.report({"ERROR"}, "No active camera")
            return {"CANCELLED"}
        key = {"DEPTH": PROP_DEPTH, "CONFIDENCE": PROP_CONF, "PHOTO": PROP_PHOTO}[self.kind]
        name = cam.get(key)
        img = bpy.data.images.get(name) if name else None
        if img is None:
            what = "photo" if self.kind == "PHOTO" else f"{self.kind.lower()} map"
            self.report({"ERROR"}, f"Camera '{cam.name}' has no {what}: run Reconstruct")
            return {"CANCELLED"}
        bcam.set_background_image(cam, img)
        if context.scene.camera is not cam:
            context.scene.camera = cam
        bcam.use_camera_resolution(context.scene, cam)
        return {"FINISHED"}


class DELS_OT_open_image(bpy.types.Operator):
    """Open this image in an Image Editor"""
    bl_idname = "dels.open_image"
    bl_label = "Open in Image Editor"

    image: StringProperty(name="Image")

    def execute(self, context):
        img = bpy.data.images.get(self.image)
        if img is None:
            self.report({"ERROR"}, f"Image '{self.image}' not found")
            return {"CANCELLED"}
        screen = context.screen
        areas = [a for a in screen.areas if a.type == "IMAGE_EDITOR"] if screen else []
        if not areas and context.window is not None:
            bpy.ops.wm.window_new()
            win = context.window_manager.windows[-1]
            area = win.screen.areas[0]
            area.type = "IMAGE_EDITOR"
            areas = [area]
        if not areas:
            self.report({"ERROR"}, "No window to show the image in")
            return {"CANCELLED"}
        areas[0].spaces.active.image = img
        return {"FINISHED"}


class DELS_OT_use_camera(bpy.types.Operator):
    """Make this camera the scene camera, with its photo's resolution and pixel aspect as the render size"""
    bl_idname = "dels.use_camera"
    bl_label = "Use Camera"
    bl_options = {"REGISTER", "UNDO"}

    camera: StringProperty(name="Camera")

    def execute(self, context):
        obj = context.scene.objects.get(self.camera) or active_camera(context)
        if obj is None or obj.type != "CAMERA":
            self.report({"ERROR"}, "No camera to use")
            return {"CANCELLED"}
        context.scene.camera = obj
        bcam.use_camera_resolution(context.scene, obj)
        space = getattr(context, "space_data", None)
        if space is not None and space.type == "VIEW_3D":
            space.region_3d.view_perspective = "CAMERA"
        return {"FINISHED"}


classes = (DELS_OT_show_depth, DELS_OT_open_image, DELS_OT_use_camera)
