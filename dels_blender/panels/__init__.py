"""Sidebar tab DELS in the 3D View: Cameras, Reconstruct, Preview (layout only)."""
import bpy

from .. import deps
from ..core.switches import PRESETS
from ..bridge import views as bviews
from ..operators._job import STATE
from ..operators.preview import active_camera
from ..operators.reconstruct import PROP_CONF, PROP_DEPTH, PROP_DATA


class _DelsPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DELS"


class VIEW3D_PT_dels_cameras(_DelsPanel, bpy.types.Panel):
    bl_label = "Cameras"
    bl_idname = "VIEW3D_PT_dels_cameras"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.operator("dels.import_colmap", icon="IMPORT")
        col.operator("dels.solve_photos", icon="IMAGE_DATA")
        cams = [o for o in context.scene.objects if o.type == "CAMERA"]
        with_photo = [o for o in cams if bviews.has_photo(o)]
        sel = [o for o in context.selected_objects if o.type == "CAMERA"]
        layout.label(text=f"{len(with_photo)} of {len(cams)} cameras have a photo, {len(sel)} selected",
                     icon="CAMERA_DATA")
        cam = active_camera(context)
        if cam is not None:
            layout.operator("dels.use_camera", text=f"Look Through {cam.name}",
                            icon="VIEW_CAMERA").camera = cam.name


class VIEW3D_PT_dels_reconstruct(_DelsPanel, bpy.types.Panel):
    bl_label = "Reconstruct"
    bl_idname = "VIEW3D_PT_dels_reconstruct"

    def draw(self, context):
        layout = self.layout
        s = context.scene.dels_settings
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(s, "num_sources")
        col.prop(s, "max_size")
        col.prop(s, "iterations")
        # the core presets: the one the switches below match is shown pressed
        row = col.row(align=True)
        row.label(text="Preset")
        current = s.preset_name()
        for p in PRESETS:
            row.operator("dels.apply_preset", text=p.name.title(), depress=p.name == current).preset = p.name
        col.prop(s, "subpartition")
        col.prop(s, "refiner")
        col.prop(s, "second_search")
        col.prop(s, "multiview")
        col.prop(s, "coherent_fusion")
        col.prop(s, "propagation")
        col.prop(s, "plane_fill")
        col.prop(s, "plane_smoothing")
        col.prop(s, "weak_fill")
        col.prop(s, "edge_selection")
        col.prop(s, "cross_view")
        col.prop(s, "refine_cameras")
        if s.refine_cameras != "OFF" and not deps.have("pycolmap"):
            col.label(text="Refine Cameras needs pycolmap (Preferences > Install dependencies)", icon="ERROR")
        col.prop(s, "beta")
        col.prop(s, "output")
        if s.output in {"MESH", "BOTH"}:
            col.prop(s, "max_rel_jump")
        col.prop(s, "point_size")
        col.prop(s, "fuse_all")
        col.prop(s, "device")
        col.prop(s, "use_all_cameras")
        if STATE["running"]:
            box = layout.box()
            box.label(text=f"{STATE['label']}: {100 * STATE['fraction']:.0f}%", icon="SORTTIME")
            if STATE["message"]:
                box.label(text=STATE["message"])
            box.label(text="Cancelling..." if STATE["cancelling"] else "Esc to cancel")
        row = layout.row()
        row.scale_y = 1.5
        row.operator("dels.reconstruct", icon="OUTLINER_OB_POINTCLOUD").use_all_cameras = s.use_all_cameras
        reason = deps.torch_missing_reason()
        if reason:
            layout.label(text="PyTorch missing: see add-on preferences", icon="ERROR")


class VIEW3D_PT_dels_preview(_DelsPanel, bpy.types.Panel):
    bl_label = "Preview"
    bl_idname = "VIEW3D_PT_dels_preview"

    def draw(self, context):
        layout = self.layout
        cam = active_camera(context)
        if cam is None:
            layout.label(text="No active camera")
            return
        layout.label(text=cam.name, icon="CAMERA_DATA")
        depth = bpy.data.images.get(cam.get(PROP_DEPTH, ""))
        if depth is None:
            layout.label(text="No depth map yet: run Reconstruct")
        else:
            try:
                layout.template_icon(icon_value=depth.preview_ensure().icon_id, scale=8.0)
            except Exception:
                pass
            row = layout.row(align=True)
            row.operator("dels.show_depth", text="Depth").kind = "DEPTH"
            row.operator("dels.show_depth", text="Confidence").kind = "CONFIDENCE"
            row.operator("dels.show_depth", text="Photo").kind = "PHOTO"
            col = layout.column(align=True)
            for key in (PROP_DEPTH, PROP_CONF, PROP_DATA):
                name = cam.get(key)
                if name and name in bpy.data.images:
                    col.operator("dels.open_image", text=name, icon="IMAGE").image = name
        imgs = [i for i in bpy.data.images if i.get("dels_camera")]
        if imgs:
            layout.label(text=f"{len(imgs)} DELS images in this file")


classes = (VIEW3D_PT_dels_cameras, VIEW3D_PT_dels_reconstruct, VIEW3D_PT_dels_preview)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
