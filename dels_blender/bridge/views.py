"""Blender camera objects (with a photo as background image) -> core Views, on the main thread."""
from __future__ import annotations

import os

import numpy as np
import bpy

from ..core.errors import DelsError
from ..core.scene import Scene, View
from . import camera as bcam
from .objects import image_to_rgb, mesh_vertices

SPARSE_PROP = "dels_sparse"      # marks the sparse point object made by the COLMAP import
POINT_ID = "point_id"            # int attribute of that object: the COLMAP point3D ids
POINT_IDS = "dels_point_ids"     # on camera objects: ids of the sparse points the camera sees


def is_camera(obj) -> bool:
    return obj is not None and obj.type == "CAMERA"


def has_photo(obj) -> bool:
    return is_camera(obj) and bcam.photo_image(obj) is not None


def sparse_points(scene) -> tuple[np.ndarray, np.ndarray]:
    """World points [P, 3] of the scene's sparse point objects and their ids [P] (-1: unknown)."""
    pts, ids = [], []
    for o in scene.objects:
        if o.type != "MESH" or not o.get(SPARSE_PROP):
            continue
        M = np.array(o.matrix_world)
        pts.append(mesh_vertices(o).astype(np.float64) @ M[:3, :3].T + M[:3, 3])
        n = len(o.data.vertices)
        a = o.data.attributes.get(POINT_ID)
        if a is not None and a.data_type == "INT" and a.domain == "POINT":
            buf = np.empty(n, np.int32)
            a.data.foreach_get("value", buf)
            ids.append(buf.astype(np.int64))
        else:
            ids.append(np.full(n, -1, np.int64))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0,), np.int64)
    return np.concatenate(pts, 0), np.concatenate(ids, 0)


def _seen_points(obj, points, ids, K, T, w, h, limit: int = 5000):
    """Sparse points a camera sees: its recorded COLMAP track ids when it has them, else the
    points in front of it that project inside its image (no occlusion test)."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0,), np.int64)
    rec = obj.get(POINT_IDS)
    if rec is not None and (ids >= 0).any():
        mine = np.asarray(list(rec), np.int64)
        sel = np.nonzero(np.isin(ids, mine))[0]
        return points[sel], ids[sel]
    x = points @ T[:3, :3].T + T[:3, 3]
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * x[:, 0] / z + K[0, 2]
        v = K[1, 1] * x[:, 1] / z + K[1, 2]
    ok = (z > 1e-9) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    sel = np.nonzero(ok)[0]
    if len(sel) > limit:
        sel = sel[np.linspace(0, len(sel) - 1, limit).astype(np.int64)]
    out_ids = np.where(ids[sel] >= 0, ids[sel], sel + (1 << 40))   # stable ids for unknown ones
    return points[sel], out_ids.astype(np.int64)


def photo_path(img) -> str | None:
    """Absolute path of an image's file on disk, or None if it only lives in Blender."""
    if img.packed_file is not None or img.source != "FILE" or not img.filepath:
        return None
    return bpy.path.abspath(img.filepath, library=img.library)


def camera_view(scene, obj, sparse=None) -> View:
    """One camera object -> View (name = the object's name). Raises DelsError on bad input."""
    img = bcam.photo_image(obj)
    if img is None:
        raise DelsError(f"Camera '{obj.name}' has no photo: add one as its background image")
    K, w, h = bcam.camera_intrinsics(scene, obj)
    T = bcam.cam_from_world_from_blender(obj.matrix_world)
    path = photo_path(img)
    pixels = None
    if path is not None:
        if not os.path.isfile(path):
            raise DelsError(f"Photo of camera '{obj.name}' not found: {path}")
        iw, ih = img.size if img.has_data else (w, h)
    else:
        if not img.has_data and img.packed_file is None and img.source == "FILE":
            raise DelsError(f"Photo of camera '{obj.name}' has no pixels")
        pixels = image_to_rgb(img)
        ih, iw = pixels.shape[:2]
        if iw == 0 or ih == 0:
            raise DelsError(f"Photo of camera '{obj.name}' has no pixels")
    if (iw, ih) != (w, h) and iw > 0 and ih > 0:
        # intrinsics refer to (w, h): scale them to the photo's size (exact with pixel centres)
        S = np.diag([iw / w, ih / h, 1.0])
        K = S @ K
        w, h = iw, ih
    points, ids = sparse if sparse is not None else (np.zeros((0, 3)), np.zeros((0,), np.int64))
    p3, pids = _seen_points(obj, points, ids, K, T, w, h)
    return View(name=obj.name, K=K, cam_from_world=T, width=int(w), height=int(h), image=pixels,
                image_path=path, points3D=p3, point_ids=pids)


def gather(context, use_all: bool) -> tuple[Scene, list[str]]:
    """All cameras with photos as the scene (sources), the selected (or all) ones as references."""
    scene = context.scene
    cams = [o for o in scene.objects if is_camera(o)]
    if use_all:
        refs = [o for o in cams if has_photo(o)]
        if not refs:
            raise DelsError("No camera in the scene has a photo as background image")
    else:
        refs = [o for o in context.selected_objects if is_camera(o)]
        if not refs:
            raise DelsError("Select the reference cameras (or use All Cameras)")
    sparse = sparse_points(scene)
    views = []
    for o in cams:
        if o in refs:
            views.append(camera_view(scene, o, sparse))  # errors on a reference are reported
        elif has_photo(o):
            try:
                views.append(camera_view(scene, o, sparse))
            except DelsError:
                pass                                       # a broken source is just not used
    if len(views) < 2:
        raise DelsError("Need at least two cameras with photos (a reference and a source)")
    return Scene(views=views), [o.name for o in refs]
