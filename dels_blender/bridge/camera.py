"""OpenCV/COLMAP pinhole cameras <-> Blender cameras.

Axes: OpenCV cameras look down +z with +y down (x right); Blender cameras look down -z with +y up.
The camera's own axes therefore differ by a flip of y and z:  blender_cam = diag(1, -1, -1) cv_cam.
World coordinates are kept as they are (the Blender world is the model's world).

Intrinsics (pixel-centre convention of COLMAP: the first pixel centre is at 0.5, i.e. coordinate 0
is the left/top image edge, which is also where Blender's view frame starts). For a resolution
W x H with pixel aspect aspx:aspy (Blender allows both >= 1), Blender's view plane gives, with
ycor = aspy / aspx and viewfac = W (horizontal sensor fit) or ycor * H (vertical fit):

    fx = lens * viewfac / sensor          fy = fx / ycor
    cx = W / 2 - shift_x * viewfac        cy = H / 2 + shift_y * viewfac / ycor

so a camera with fx != fy uses the pixel aspect aspx / aspy = fy / fx.
"""
from __future__ import annotations

import numpy as np

SENSOR_MM = 36.0
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])   # Blender camera axes expressed in OpenCV camera axes

# custom properties on the camera *object* recording the photo size its intrinsics refer to
PROP_W, PROP_H = "dels_width", "dels_height"
PROP_ASPX, PROP_ASPY = "dels_pixel_aspect_x", "dels_pixel_aspect_y"
PROP_IMAGE = "dels_image_name"
# the photo a camera was imported with, kept while a depth map is shown as its background
PROP_PHOTO = "dels_photo"


def world_from_blender_camera(cam_from_world: np.ndarray) -> np.ndarray:
    """[4, 4] OpenCV cam_from_world -> [4, 4] Blender camera object matrix_world."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = R.T
    world_from_cam[:3, 3] = -R.T @ t
    return world_from_cam @ FLIP


def cam_from_world_from_blender(matrix_world) -> np.ndarray:
    """Blender camera matrix_world (scale ignored) -> [4, 4] OpenCV cam_from_world."""
    M = np.array(matrix_world, dtype=np.float64).reshape(4, 4)
    # remove scale so that a scaled camera object still gives a rigid transform
    Rm = M[:3, :3]
    U, _, Vt = np.linalg.svd(Rm)
    Rn = U @ Vt
    M = M.copy()
    M[:3, :3] = Rn
    world_from_cv = M @ FLIP
    R = world_from_cv[:3, :3].T
    t = -R @ world_from_cv[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def pixel_aspect(fx: float, fy: float) -> tuple[float, float]:
    """Blender's pixel_aspect_x, pixel_aspect_y (both >= 1) for focal lengths fx, fy in pixels."""
    r = fy / fx
    return (r, 1.0) if r >= 1.0 else (1.0, 1.0 / r)


def intrinsics_to_blender(K: np.ndarray, width: int, height: int) -> dict:
    """K [3, 3] at (width, height) -> Blender camera data + render settings (a plain dict)."""
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    aspx, aspy = pixel_aspect(fx, fy)
    ycor = aspy / aspx
    horizontal = aspx * width >= aspy * height
    viewfac = width if horizontal else ycor * height
    lens = fx * SENSOR_MM / viewfac
    return dict(
        lens=lens,
        sensor_fit="HORIZONTAL" if horizontal else "VERTICAL",
        sensor_width=SENSOR_MM if horizontal else SENSOR_MM * aspx * width / (aspy * height),
        sensor_height=SENSOR_MM if not horizontal else SENSOR_MM * aspy * height / (aspx * width),
        shift_x=(width / 2.0 - cx) / viewfac,
        shift_y=(cy - height / 2.0) * ycor / viewfac,
        resolution_x=int(width), resolution_y=int(height),
        pixel_aspect_x=aspx, pixel_aspect_y=aspy,
    )


def blender_to_intrinsics(lens: float, sensor_fit: str, sensor_width: float, sensor_height: float,
                          shift_x: float, shift_y: float, width: int, height: int,
                          pixel_aspect_x: float = 1.0, pixel_aspect_y: float = 1.0) -> np.ndarray:
    """Blender camera parameters at resolution (width, height) -> K [3, 3] (inverse of above)."""
    aspx, aspy = float(pixel_aspect_x), float(pixel_aspect_y)
    ycor = aspy / aspx
    if sensor_fit == "AUTO":
        horizontal = aspx * width >= aspy * height
        sensor = sensor_width          # AUTO always measures the sensor width
    elif sensor_fit == "HORIZONTAL":
        horizontal, sensor = True, sensor_width
    else:
        horizontal, sensor = False, sensor_height
    viewfac = width if horizontal else ycor * height
    fx = lens * viewfac / sensor
    fy = fx / ycor
    cx = width / 2.0 - shift_x * viewfac
    cy = height / 2.0 + shift_y * viewfac / ycor
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# bpy side


def apply_to_camera(obj, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int) -> None:
    """Set a Blender camera object's data and pose from an OpenCV camera (exactly)."""
    from mathutils import Matrix
    p = intrinsics_to_blender(K, width, height)
    cam = obj.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    cam.sensor_fit = p["sensor_fit"]
    cam.sensor_width = p["sensor_width"]
    cam.sensor_height = p["sensor_height"]
    cam.lens = p["lens"]
    cam.shift_x = p["shift_x"]
    cam.shift_y = p["shift_y"]
    obj.matrix_world = Matrix(world_from_blender_camera(cam_from_world).tolist())
    obj[PROP_W] = int(width)
    obj[PROP_H] = int(height)
    obj[PROP_ASPX] = float(p["pixel_aspect_x"])
    obj[PROP_ASPY] = float(p["pixel_aspect_y"])


def camera_size(scene, obj) -> tuple[int, int, float, float]:
    """(width, height, pixel_aspect_x, pixel_aspect_y) a camera object's intrinsics refer to:
    its recorded photo size, else its background image's size, else the scene's render size."""
    r = scene.render
    if PROP_W in obj and PROP_H in obj:
        return (int(obj[PROP_W]), int(obj[PROP_H]), float(obj.get(PROP_ASPX, 1.0)),
                float(obj.get(PROP_ASPY, 1.0)))
    img = background_image(obj)
    if img is not None and img.size[0] > 0 and img.size[1] > 0:
        return int(img.size[0]), int(img.size[1]), r.pixel_aspect_x, r.pixel_aspect_y
    return (int(r.resolution_x * r.resolution_percentage / 100),
            int(r.resolution_y * r.resolution_percentage / 100), r.pixel_aspect_x, r.pixel_aspect_y)


def use_camera_resolution(scene, obj) -> None:
    """Make the scene's render resolution and pixel aspect those of this camera's photo."""
    w, h, ax, ay = camera_size(scene, obj)
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    r.pixel_aspect_x, r.pixel_aspect_y = ax, ay


def camera_intrinsics(scene, obj) -> tuple[np.ndarray, int, int]:
    """A Blender camera object -> (K [3, 3], width, height) in OpenCV's convention."""
    cam = obj.data
    if cam.type != "PERSP":
        from ..core.errors import DelsError
        raise DelsError(f"camera '{obj.name}' is not a perspective camera")
    w, h, ax, ay = camera_size(scene, obj)
    K = blender_to_intrinsics(cam.lens, cam.sensor_fit, cam.sensor_width, cam.sensor_height,
                              cam.shift_x, cam.shift_y, w, h, ax, ay)
    return K, w, h


def background_image(obj):
    """The first image background of a camera object (bpy.types.Image) or None."""
    cam = getattr(obj, "data", None)
    if cam is None or not hasattr(cam, "background_images"):
        return None
    for bg in cam.background_images:
        if bg.source == "IMAGE" and bg.image is not None:
            return bg.image
    return None


def photo_image(obj):
    """The camera's photo: the one recorded before a depth preview replaced it, else its
    background image."""
    import bpy
    name = obj.get(PROP_PHOTO) if obj is not None else None
    if name:
        img = bpy.data.images.get(name)
        if img is not None:
            return img
    return background_image(obj)


def set_background_image(obj, image, alpha: float = 1.0) -> None:
    """Show `image` behind the camera's view (replaces an earlier image background of ours)."""
    cam = obj.data
    bg = None
    for b in cam.background_images:
        if b.source == "IMAGE":
            bg = b
            break
    if bg is None:
        bg = cam.background_images.new()
    bg.source = "IMAGE"
    bg.image = image
    bg.alpha = alpha
    bg.frame_method = "STRETCH"   # the photo covers exactly the camera frame
    bg.display_depth = "BACK"
    cam.show_background_images = True
