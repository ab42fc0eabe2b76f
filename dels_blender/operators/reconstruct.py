"""dels.reconstruct: selected (or all) cameras -> core pipeline -> points / meshes / depth images."""

import json

import numpy as np
import bpy
from bpy.props import BoolProperty

from .. import deps
from ..core.errors import DelsError
from ..bridge import camera as bcam
from ..bridge import objects as bobj
from ..bridge import views as bviews
from ._job import JobOperator

RESULT_COLLECTION = "DELS Reconstruction"
# custom properties on camera objects naming their latest depth images
PROP_DEPTH, PROP_CONF, PROP_DATA = "dels_depth", "dels_confidence", "dels_depth_data"
PROP_PHOTO = bcam.PROP_PHOTO


def _pipeline():
    try:
        from ..core.pipeline import reconstruct
    except ImportError as e:
        if "torch" in str(e):
            raise DelsError(deps.torch_missing_reason() or str(e)) from None
        raise DelsError(f"The DELS core pipeline is missing ({e})") from None
    return reconstruct


def _unique_name(base: str, existing) -> str:
    if base not in existing:
        return base
    i = 1
    while f"{base}.{i:03d}" in existing:
        i += 1
    return f"{base}.{i:03d}"


def build_outputs(context, result, options: dict) -> bpy.types.Collection:
    """Blender data for a ReconstructionResult in a new, uniquely named collection."""
    from ..core.depth_colors import colorize_confidence, colorize_depth
    from ..core.mesh import depth_to_mesh, remap_uv

    scene = context.scene
    coll = bpy.data.collections.new(_unique_name(RESULT_COLLECTION, bpy.data.collections))
    scene.collection.children.link(coll)
    coll["dels_summary"] = json.dumps(result.summary, default=str)[:60000]
    output = options["output"]
    for vr in result.views:
        cam = scene.objects.get(vr.name)
        label = vr.name
        depth = np.asarray(vr.depth, np.float32)
        valid = depth > 0
        zmed = float(np.median(depth[valid])) if valid.any() else 1.0
        radius = 0.5 * options["point_size"] * zmed / float(vr.K[0, 0])
        if output in {"POINTS", "BOTH"} and len(vr.points):
            o = bobj.new_points_object(f"DELS points {label}", vr.points.xyz, vr.points.rgb,
                                       vr.points.confidence, coll, radius)
            o["dels_camera"] = label
        if output in {"MESH", "BOTH"}:
            V, F, UV = depth_to_mesh(depth, vr.K, vr.cam_from_world, options["max_rel_jump"])
            if len(F):
                photo = bcam.photo_image(cam) if cam is not None else None
                original = options.get("originals", {}).get(vr.name)
                if photo is not None and original is not None:
                    # map the full photo, not the resized/cropped copy the depth was made on
                    K_o, w_o, h_o = original
                    UV = remap_uv(UV, vr.K, (depth.shape[1], depth.shape[0]), K_o, (w_o, h_o))
                else:
                    photo = bobj.image_from_rgb(f"DELS photo {label}", vr.image)
                o = bobj.new_mesh_object(f"DELS mesh {label}", V, F, UV, photo, coll)
                o["dels_camera"] = label
        img_d = bobj.image_from_rgb(f"DELS depth {label}", colorize_depth(depth))
        img_c = bobj.image_from_rgb(f"DELS confidence {label}", colorize_confidence(vr.confidence))
        img_r = bobj.image_from_data(f"DELS depth data {label}", depth)
        for img in (img_d, img_c, img_r):
            img["dels_camera"] = label
            img["dels_collection"] = coll.name
        if cam is not None:
            bg = bcam.background_image(cam)
            if PROP_PHOTO not in cam and bg is not None:
                cam[PROP_PHOTO] = bg.name
            cam[PROP_DEPTH], cam[PROP_CONF], cam[PROP_DATA] = img_d.name, img_c.name, img_r.name
    fused = result.fused
    if options["fuse_all"] and fused is not None and len(fused):
        zmeds = [float(np.median(v.depth[v.depth > 0])) / float(v.K[0, 0])
                 for v in result.views if (v.depth > 0).any()]
        radius = 0.5 * options["point_size"] * (float(np.median(zmeds)) if zmeds else 0.005)
        bobj.new_points_object("DELS fused points", fused.xyz, fused.rgb, fused.confidence, coll, radius)
    return coll


class DELS_OT_reconstruct(JobOperator, bpy.types.Operator):
    """Reconstruct depth, points and meshes for the selected cameras with DELS-MVS (Esc cancels)"""
    bl_idname = "dels.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"UNDO"}      # no redo panel: re-running a long job synchronously would block
    job_label = "DELS Reconstruct"

    use_all_cameras: BoolProperty(
        name="All Cameras", default=False,
        description="Use every camera with a photo as reference, not only the selected ones")

    @classmethod
    def poll(cls, context):
        if cls.busy():
            cls.poll_message_set("A DELS job is running")
            return False
        reason = deps.torch_missing_reason()
        if reason:
            cls.poll_message_set(reason)
            return False
        return True

    def modal(self, context, event):
        return JobOperator.modal(self, context, event)

    def prepare(self, context):
        reason = deps.torch_missing_reason()
        if reason:
            raise DelsError(reason)
        from ..preferences import get_prefs
        settings = context.scene.dels_settings
        scene, refs = bviews.gather(context, self.use_all_cameras or settings.use_all_cameras)
        config = settings.to_config(get_prefs(context), refs)
        options = dict(output=settings.output, fuse_all=settings.fuse_all,
                       max_rel_jump=settings.max_rel_jump, point_size=settings.point_size,
                       originals={v.name: (v.K.copy(), v.width, v.height) for v in scene.views})
        self._options = options

        def work(progress, cancel):
            progress(0.0, "Loading photos")
            reconstruct = _pipeline()
            return reconstruct(scene, config, progress=progress, cancel=cancel)
        return work

    def finish(self, context, result):
        coll = build_outputs(context, result, self._options)
        n = sum(len(v.points) for v in result.views)
        refinement = result.summary.get("camera_refinement")
        if refinement:
            from ..core.camera_refinement import RefinementReport
            self.report({"INFO"}, RefinementReport(**refinement).line())
        guessed = [r for r, how in result.summary.get("initial_depth_source", {}).items() if how == "baseline"]
        if guessed:
            from ..core.initial_depth import BASELINE_MULTIPLE
            self.report({"WARNING"}, f"{len(guessed)} reference(s) without sparse points, with camera axes that do not "
                                     f"meet: the search started at {BASELINE_MULTIPLE:g}x the distance between the "
                                     "cameras (import a COLMAP model with points for a start from the scene)")
        self.report({"INFO"}, f"Reconstructed {len(result.views)} views, {n} points into '{coll.name}'")
