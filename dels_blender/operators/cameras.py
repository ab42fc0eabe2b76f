"""Cameras in: COLMAP import and solving cameras from photos (both end in `build_cameras`)."""

import os

import numpy as np
import bpy
from bpy.props import StringProperty

from ..core.errors import DelsError
from ..bridge import camera as bcam
from ..bridge import objects as bobj
from ..bridge.views import POINT_ID, POINT_IDS, SPARSE_PROP
from . import _sfm
from ._job import JobOperator, one_line

CAMERAS_COLLECTION = "DELS Cameras"


def _read_colmap(sparse_dir: str, image_dir: str, undistort_dir: str | None = None):
    from ..core.io.colmap import read_colmap
    return read_colmap(sparse_dir, image_dir, undistort_dir=undistort_dir)


def undistort_dir_for(sparse_dir: str) -> str:
    """Where a distorted model's undistorted copy is kept (reused by the core on re-import)."""
    return os.path.normpath(sparse_dir) + "_undistorted"


def load_model(sparse_dir: str, image_dir: str | None):
    """Read a COLMAP model through the core (which undistorts distorted cameras with pycolmap)."""
    if not os.path.isdir(sparse_dir):
        raise DelsError(f"Model folder not found: {sparse_dir}")
    if not image_dir:
        raise DelsError(f"No image folder given and none found next to {sparse_dir}")
    scene = _read_colmap(sparse_dir, image_dir, undistort_dir_for(sparse_dir))
    if not scene.views:
        raise DelsError(f"The COLMAP model in {sparse_dir} has no images")
    return scene


def build_cameras(context, scene) -> bpy.types.Collection:
    """One Blender camera per view (exact intrinsics and pose, the photo as background image)
    and the sparse points as a point object, in a new collection."""
    bl_scene = context.scene
    coll = bpy.data.collections.new(CAMERAS_COLLECTION)
    bl_scene.collection.children.link(coll)
    first = None
    centres = np.stack([v.projection_center() for v in scene.views])
    if len(centres) > 1:
        dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        np.fill_diagonal(dist, np.inf)
        spacing = float(np.median(dist.min(1)))
    else:
        spacing = 1.0
    spacing = spacing if np.isfinite(spacing) and spacing > 0 else 1.0
    made = {}
    for v in scene.views:
        cam = bpy.data.cameras.new(v.stem)
        obj = bpy.data.objects.new(v.stem, cam)
        coll.objects.link(obj)
        bcam.apply_to_camera(obj, v.K, v.cam_from_world, v.width, v.height)
        obj[bcam.PROP_IMAGE] = v.name
        made[v.name] = obj
        cam.display_size = 0.3 * spacing       # cameras drawn at the scale of the rig
        cam.clip_start = 0.01 * spacing
        cam.clip_end = max(cam.clip_end, 1000.0 * spacing)
        if v.image_path and os.path.isfile(v.image_path):
            img = bpy.data.images.load(v.image_path, check_existing=True)
        elif v.image is not None:
            img = bobj.image_from_rgb(v.name, v.image)
        else:
            raise DelsError(f"Photo not found: {v.image_path or v.name}")
        bcam.set_background_image(obj, img)
        first = first or obj
    # sparse points (union over views by point id); each camera keeps the ids it sees so that
    # scene cameras give the core the same co-visibility as the COLMAP model
    ids, pts = [], []
    for v in scene.views:
        if len(v.points3D) and len(v.point_ids) == len(v.points3D):
            pts.append(np.asarray(v.points3D, np.float64).reshape(-1, 3))
            ids.append(np.asarray(v.point_ids, np.int64).reshape(-1))
    if pts:
        P, I = np.concatenate(pts), np.concatenate(ids)
        I, first_idx = np.unique(I, return_index=True)
        P = P[first_idx]
        dist = np.median(np.linalg.norm(P - centres[0], axis=1)) if len(P) else 1.0
        obj = bobj.new_points_object("DELS sparse points", P, np.full((len(P), 3), 200, np.uint8),
                                     None, coll, radius=float(dist) * 0.002)
        attr = obj.data.attributes.new(POINT_ID, "INT", "POINT")
        attr.data.foreach_set("value", I.astype(np.int32))
        obj[SPARSE_PROP] = True
        for v in scene.views:
            if len(v.point_ids):
                made[v.name][POINT_IDS] = np.asarray(v.point_ids, np.int32).tolist()
    if first is not None:
        bl_scene.camera = first
        bcam.use_camera_resolution(bl_scene, first)
    return coll


class DELS_OT_import_colmap(bpy.types.Operator):
    """Import a COLMAP model (cameras, images, points3D; binary or text) as Blender cameras with their photos"""
    bl_idname = "dels.import_colmap"
    bl_label = "Import COLMAP Model"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Model Folder", subtype="DIR_PATH",
                              description="Folder with cameras, images and points3D (.bin or .txt)")
    image_directory: StringProperty(name="Image Folder", subtype="DIR_PATH",
                                    description="Folder with the photos (empty: guess images/ next to the model)")
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        sparse = bpy.path.abspath(self.directory)
        images = bpy.path.abspath(self.image_directory) if self.image_directory else _sfm.find_image_dir(sparse)
        try:
            scene = load_model(sparse, images)
            coll = build_cameras(context, scene)
        except DelsError as e:
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        except Exception as e:
            import traceback
            traceback.print_exc()
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Imported {len(scene.views)} cameras into '{coll.name}'")
        return {"FINISHED"}


class DELS_OT_solve_photos(JobOperator, bpy.types.Operator):
    """Solve cameras from a folder of photos with pycolmap (features, matching, mapping, undistortion) and import them"""
    bl_idname = "dels.solve_photos"
    bl_label = "Solve Cameras from Photos"
    bl_options = {"UNDO"}      # no redo panel: re-running a long job synchronously would block
    job_label = "Solving cameras"

    directory: StringProperty(name="Photo Folder", subtype="DIR_PATH",
                              description="Folder of overlapping photos")
    output_directory: StringProperty(name="Output Folder", subtype="DIR_PATH",
                                     description="Where the solved model goes (empty: <photos>_dels_sfm next to the photo folder)")
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        from .. import deps
        if cls.busy():
            cls.poll_message_set("A DELS job is running")
            return False
        if not deps.have("pycolmap"):
            cls.poll_message_set("pycolmap is not installed: Preferences > Add-ons > DELS-MVS > Install dependencies")
            return False
        return True

    def invoke(self, context, event):
        if not self.directory and not bpy.app.background:
            self._modal_after_select = True
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return JobOperator.invoke(self, context, event)

    def modal(self, context, event):
        return JobOperator.modal(self, context, event)

    def prepare(self, context):
        photos = os.path.normpath(bpy.path.abspath(self.directory))
        if not os.path.isdir(photos):
            raise DelsError(f"Photo folder not found: {photos}")
        out = bpy.path.abspath(self.output_directory) if self.output_directory else photos + "_dels_sfm"

        def work(progress, cancel):
            model = _sfm.solve(photos, out, progress, cancel)
            progress(0.9, "Undistorting photos")
            scene = _read_colmap(model, photos, os.path.join(out, "undistorted"))
            progress(1.0, "Cameras solved")
            return scene
        return work

    def finish(self, context, scene):
        coll = build_cameras(context, scene)
        self.report({"INFO"}, f"Solved {len(scene.views)} cameras into '{coll.name}'")


classes = (DELS_OT_import_colmap, DELS_OT_solve_photos)
