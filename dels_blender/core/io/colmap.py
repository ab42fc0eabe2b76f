"""COLMAP models (binary or text) <-> Scene, through pycolmap.

Cameras: SIMPLE_PINHOLE and PINHOLE are used as they are; SIMPLE_RADIAL / RADIAL / OPENCV /
FULL_OPENCV with all distortion coefficients zero are pinhole too; any other perspective model
is undistorted with `pycolmap.undistort_images` into a folder (the `undistort_dir` given, reused
when it already holds the undistortion of the same model, else a new temporary folder) and the
undistorted model and images are read instead. Spherical models are refused.

Poses are COLMAP's `cam_from_world` (world -> camera, OpenCV axes); pixel convention COLMAP's
(first pixel centre at 0.5), which is `core.scene`'s.
"""
from __future__ import annotations

import json
import os
import tempfile
from typing import Optional

import numpy as np

from ..colmap_tasks import one_line
from ..errors import DelsError
from ..scene import Scene, View

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
# models that are pinhole when all their extra (distortion) parameters are zero
RADTAN_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
_MODEL_FILES = ("cameras", "images", "points3D")
_STAMP = "dels_undistort.json"


def _call(obj, name):
    """pycolmap exposes some members as methods in one version and properties in another."""
    v = getattr(obj, name)
    return v() if callable(v) else v


def _has_model(d: str) -> bool:
    return any(os.path.isfile(os.path.join(d, "cameras" + ext)) for ext in (".bin", ".txt"))


def find_model_dir(sparse_dir: str) -> str:
    """The folder holding cameras.{bin,txt}: sparse_dir itself, or its '0' / 'sparse' / 'sparse/0'."""
    if not os.path.isdir(sparse_dir):
        raise DelsError(f"COLMAP model folder not found: {sparse_dir}")
    for sub in ("", "0", "sparse", os.path.join("sparse", "0")):
        d = os.path.join(sparse_dir, sub) if sub else sparse_dir
        if os.path.isdir(d) and _has_model(d):
            return d
    raise DelsError(f"no COLMAP model in {sparse_dir} (expected cameras, images and points3D "
                    "as .bin or .txt)")


def _model_name(cam) -> str:
    name = getattr(cam, "model_name", None)
    if name is None or callable(name):
        name = cam.model.name
    return str(name)


def _is_pinhole(cam) -> bool:
    name = _model_name(cam)
    if name in PINHOLE_MODELS:
        return True
    if name in RADTAN_MODELS:
        params = np.asarray(cam.params, dtype=np.float64)
        extra = list(_call(cam, "extra_params_idxs"))
        return bool(np.all(params[extra] == 0.0))
    return False


def _load_reconstruction(model_dir: str):
    import pycolmap

    try:
        return pycolmap.Reconstruction(model_dir)
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with C++ file:line prefixes
        err = e
    # name an unknown camera model in a text model ("Camera model does not exist" otherwise)
    cams_txt = os.path.join(model_dir, "cameras.txt")
    known = getattr(getattr(pycolmap, "CameraModelId", None), "__members__", None)
    if known and os.path.isfile(cams_txt):
        with open(cams_txt, errors="replace") as f:
            for lineno, ln in enumerate(f, 1):
                toks = ln.split()
                if len(toks) >= 2 and not toks[0].startswith("#") and toks[1] not in known:
                    raise DelsError(f"unknown camera model '{toks[1]}' in {cams_txt} line "
                                    f"{lineno}") from None
    raise DelsError(f"cannot read COLMAP model {model_dir}: {one_line(err)}") from None


def _registered_images(rec) -> list:
    images = []
    for image_id in sorted(rec.images.keys()):
        im = rec.images[image_id]
        has_pose = getattr(im, "has_pose", None)
        if has_pose is None:
            has_pose = getattr(im, "registered", True)
        if callable(has_pose):
            has_pose = has_pose()
        if has_pose:
            images.append(im)
    return images


def _stamp_for(model_dir: str, image_dir: str) -> dict:
    files = {}
    for f in sorted(os.listdir(model_dir)):
        p = os.path.join(model_dir, f)
        if os.path.isfile(p):
            st = os.stat(p)
            files[f] = [st.st_size, st.st_mtime_ns]
    return {"model_dir": os.path.abspath(model_dir), "image_dir": os.path.abspath(image_dir),
            "files": files}


def _undistort(model_dir: str, image_dir: str, names: list[str],
               undistort_dir: Optional[str]) -> tuple[str, str]:
    """Undistort the model and its images; returns (sparse dir, image dir) of the result."""
    import pycolmap

    stamp = _stamp_for(model_dir, image_dir)
    if undistort_dir:
        out = undistort_dir
        stamp_path = os.path.join(out, _STAMP)
        if os.path.isfile(stamp_path):
            try:
                with open(stamp_path) as f:
                    if json.load(f) == stamp and _has_model(os.path.join(out, "sparse")):
                        return os.path.join(out, "sparse"), os.path.join(out, "images")
            except (OSError, ValueError):
                pass
        os.makedirs(out, exist_ok=True)
    else:
        out = tempfile.mkdtemp(prefix="dels_undistorted_")
    try:
        pycolmap.undistort_images(out, model_dir, image_dir, image_names=names)
    except Exception as e:
        raise DelsError(f"cannot undistort the COLMAP model {model_dir} into {out}: "
                        f"{one_line(e)}") from None
    sparse = os.path.join(out, "sparse")
    if not _has_model(sparse):
        raise DelsError(f"undistorting the COLMAP model {model_dir} produced no model in {sparse}")
    with open(os.path.join(out, _STAMP), "w") as f:
        json.dump(stamp, f)
    return sparse, os.path.join(out, "images")


def read_colmap(sparse_dir: str, image_dir: str, undistort_dir: Optional[str] = None,
                _allow_undistort: bool = True) -> Scene:
    """Read a COLMAP model (binary or text) and its image folder into a Scene.

    sparse_dir: the model folder (or its parent holding '0/' or 'sparse/').
    image_dir: the folder image names are relative to.
    undistort_dir: where distorted models get undistorted (cache reused on the next call);
        None: a new temporary folder.
    Views come in image-id order (the order MVSNet-style pair.txt indices refer to), each with
    K [3, 3], cam_from_world [4, 4], size, image_path, and the sparse points it sees.
    Raises DelsError for a missing folder, an unreadable or empty model, a missing image file,
    or a camera model that cannot be made pinhole.
    """
    model_dir = find_model_dir(sparse_dir)
    if not os.path.isdir(image_dir):
        raise DelsError(f"image folder not found: {image_dir}")
    rec = _load_reconstruction(model_dir)
    images = _registered_images(rec)
    if not images:
        raise DelsError(f"COLMAP model {model_dir} has no registered images")

    for im in images:
        path = os.path.join(image_dir, im.name)
        if not os.path.isfile(path):
            raise DelsError(f"image not found: {path} (image '{im.name}' of the COLMAP model "
                            f"{model_dir})")

    distorted = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        name = _model_name(cam)
        spherical = _call(cam, "is_spherical") if hasattr(cam, "is_spherical") else False
        if spherical or name == "EQUIRECTANGULAR":
            raise DelsError(f"camera model {name} of image '{im.name}' is not supported: DELS-MVS "
                            "needs perspective cameras")
        if not _is_pinhole(cam):
            distorted.append((im.name, name))
    if distorted:
        if not _allow_undistort:
            name, model = distorted[0]
            raise DelsError(f"camera of image '{name}' is still {model} after undistortion; "
                            "give a PINHOLE model")
        usparse, uimages = _undistort(model_dir, image_dir, [im.name for im in images],
                                      undistort_dir)
        return read_colmap(usparse, uimages, _allow_undistort=False)

    # sparse points seen by each registered image, from the tracks
    reg_ids = {im.image_id for im in images}
    seen: dict[int, list[int]] = {i: [] for i in reg_ids}
    xyz: dict[int, np.ndarray] = {}
    for pid, pt in rec.points3D.items():
        track = pt.track.elements
        if not track:
            continue
        xyz[pid] = np.asarray(pt.xyz, dtype=np.float64)
        for el in track:
            if el.image_id in seen:
                seen[el.image_id].append(pid)

    views = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        T = np.eye(4)
        T[:3, :] = np.asarray(_call(im, "cam_from_world").matrix(), dtype=np.float64)
        ids = np.unique(np.asarray(seen[im.image_id], dtype=np.int64))
        pts = np.stack([xyz[i] for i in ids]) if len(ids) else np.zeros((0, 3))
        views.append(View(
            name=im.name,
            K=np.asarray(cam.calibration_matrix(), dtype=np.float64),
            cam_from_world=T,
            width=int(cam.width), height=int(cam.height),
            image_path=os.path.join(image_dir, im.name),
            points3D=pts, point_ids=ids))
    return Scene(views=views)


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (COLMAP's convention)."""
    R = np.asarray(R, dtype=np.float64)
    # symmetric 4x4 whose largest eigenvector is the quaternion (Bar-Itzhack), robust to noise
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.flat
    Km = np.array([
        [Rxx - Ryy - Rzz, 0, 0, 0],
        [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
        [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
        [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz]]) / 3.0
    w, V = np.linalg.eigh(Km)
    q = V[[3, 0, 1, 2], np.argmax(w)]
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def write_colmap_text(scene: Scene, sparse_dir: str,
                      colors: Optional[dict[int, tuple[int, int, int]]] = None) -> None:
    """Write the scene as a COLMAP text model (cameras.txt, images.txt, points3D.txt), PINHOLE.

    One camera per view. Each view's points become observations at their projections with the
    view's K (points with point_ids shared between views form one track; points without ids get
    new ones). colors: optional {point id: (r, g, b)}, default grey.
    """
    os.makedirs(sparse_dir, exist_ok=True)
    fmt = "{:.17g}".format
    next_id = 1 + max([int(v.point_ids.max()) for v in scene.views if len(v.point_ids)] or [0])
    points: dict[int, np.ndarray] = {}
    tracks: dict[int, list[tuple[int, int]]] = {}
    cam_lines, img_lines = [], []
    for i, v in enumerate(scene.views):
        cid = iid = i + 1
        K = np.asarray(v.K, dtype=np.float64)
        if abs(K[0, 1]) > 1e-12 * abs(K[0, 0]):
            raise DelsError(f"view '{v.name}' has a skewed K; COLMAP's PINHOLE has no skew")
        cam_lines.append(" ".join([str(cid), "PINHOLE", str(int(v.width)), str(int(v.height)),
                                   fmt(K[0, 0]), fmt(K[1, 1]), fmt(K[0, 2]), fmt(K[1, 2])]))
        q = rotmat_to_qvec(v.R)
        img_lines.append(" ".join([str(iid)] + [fmt(x) for x in q] + [fmt(x) for x in v.t]
                                  + [str(cid), v.name]))
        ids = [int(p) for p in v.point_ids] if len(v.point_ids) == len(v.points3D) else []
        if not ids and len(v.points3D):
            ids = list(range(next_id, next_id + len(v.points3D)))
            next_id += len(v.points3D)
        obs = []
        if len(v.points3D):
            Xc = np.asarray(v.points3D, dtype=np.float64) @ v.R.T + v.t
            uvw = Xc @ K.T
            z = np.where(np.abs(uvw[:, 2:]) > 1e-12, uvw[:, 2:], 1e-12)
            uv = uvw[:, :2] / z
            for j, (pid, X) in enumerate(zip(ids, v.points3D)):
                if pid < 0:
                    raise DelsError(f"view '{v.name}' has a negative point id {pid}")
                points.setdefault(pid, np.asarray(X, dtype=np.float64))
                tracks.setdefault(pid, []).append((iid, j))
                obs.append(f"{fmt(uv[j, 0])} {fmt(uv[j, 1])} {pid}")
        img_lines.append(" ".join(obs))

    with open(os.path.join(sparse_dir, "cameras.txt"), "w") as f:
        f.write("# Camera list with one line of data per camera:\n"
                "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                f"# Number of cameras: {len(scene.views)}\n")
        f.write("\n".join(cam_lines) + "\n")
    with open(os.path.join(sparse_dir, "images.txt"), "w") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                f"# Number of images: {len(scene.views)}\n")
        f.write("\n".join(img_lines) + "\n")
    with open(os.path.join(sparse_dir, "points3D.txt"), "w") as f:
        f.write("# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                f"# Number of points: {len(points)}\n")
        for pid in sorted(points):
            X = points[pid]
            rgb = (colors or {}).get(pid, (128, 128, 128))
            tr = " ".join(f"{a} {b}" for a, b in tracks[pid])
            f.write(f"{pid} {fmt(X[0])} {fmt(X[1])} {fmt(X[2])} "
                    f"{int(rgb[0])} {int(rgb[1])} {int(rgb[2])} 0 {tr}\n")
