"""Writing results to disk without ever destroying earlier outputs: every file is written under a
temporary name in the same folder and renamed into place only when complete."""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from .depth_colors import colorize_confidence, colorize_depth
from .errors import DelsError
from .results import PointCloud, ReconstructionResult


def _atomic(path: str, write) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_npy(path: str, array: np.ndarray) -> None:
    def w(tmp):
        with open(tmp, "wb") as f:
            np.save(f, array)
    _atomic(path, w)


def write_png(path: str, rgb: np.ndarray) -> None:
    import cv2

    def w(tmp):
        if not cv2.imwrite(tmp, np.ascontiguousarray(rgb[..., ::-1])):
            raise DelsError(f"could not write {path}")
    _atomic(path, w)


def write_ply(path: str, cloud: PointCloud) -> None:
    """Binary little-endian PLY: x y z nx ny nz (float32), red green blue (uint8), confidence (float32)."""
    n = len(cloud)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4")])
    rec = np.empty(n, dt)
    rec["x"], rec["y"], rec["z"] = cloud.xyz.T
    rec["nx"], rec["ny"], rec["nz"] = cloud.normal.T
    rec["red"], rec["green"], rec["blue"] = cloud.rgb.T
    rec["confidence"] = cloud.confidence
    header = ("ply\nformat binary_little_endian 1.0\ncomment DELS-MVS\n"
              f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property float confidence\nend_header\n").encode()

    def w(tmp):
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(rec.tobytes())
    _atomic(path, w)


def read_ply(path: str) -> PointCloud:
    """Reads what write_ply writes."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int([l for l in data[:end].decode().splitlines() if l.startswith("element vertex")][0].split()[-1])
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4")])
    rec = np.frombuffer(data[end:end + n * dt.itemsize], dt)
    return PointCloud(np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["red"], rec["green"], rec["blue"]], 1),
                      rec["confidence"].copy(), np.stack([rec["nx"], rec["ny"], rec["nz"]], 1))


def write_result(result: ReconstructionResult, out_dir: str) -> dict:
    """OUT/depth/<stem>.npy, OUT/confidence/<stem>.npy, OUT/preview/<stem>_{depth,confidence}.png,
    OUT/fused.ply, OUT/summary.json, and OUT/refined_cameras/ (a COLMAP text model) when the
    cameras were refined. Returns the paths written."""
    paths = {}
    for v in result.views:
        p = os.path.join(out_dir, "depth", v.stem + ".npy")
        write_npy(p, v.depth.astype(np.float32))
        write_npy(os.path.join(out_dir, "confidence", v.stem + ".npy"), v.confidence.astype(np.float32))
        write_png(os.path.join(out_dir, "preview", v.stem + "_depth.png"), colorize_depth(v.depth))
        write_png(os.path.join(out_dir, "preview", v.stem + "_confidence.png"), colorize_confidence(v.confidence))
        paths[v.name] = p
    write_ply(os.path.join(out_dir, "fused.ply"), result.fused)
    if result.refined_scene is not None:
        from .io.colmap import write_colmap_text
        write_colmap_text(result.refined_scene, os.path.join(out_dir, "refined_cameras"))

    def w(tmp):
        with open(tmp, "w") as f:
            json.dump(result.summary, f, indent=2, default=str)
    _atomic(os.path.join(out_dir, "summary.json"), w)
    return paths
