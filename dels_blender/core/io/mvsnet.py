"""MVSNet-style folders <-> Scene, and source-view lists (pair.txt, pairs.txt).

Layout (as in MVSNet / its DTU and BlendedMVS releases)::

    root/images/00000000.jpg (or .png ...)   the photographs, 8-digit view ids
    root/cams/00000000_cam.txt               camera of view 0
    root/pair.txt                            optional: source views per reference

Cam file::

    extrinsic
    r11 r12 r13 t1          4x4 world-to-camera (cam_from_world, OpenCV axes)
    ...
    0 0 0 1

    intrinsic
    fx 0 cx                 3x3 K
    0 fy cy
    0 0 1

    DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]      optional

The intrinsics are taken as given, in COLMAP's pixel convention (the first pixel's centre at
0.5), which is how MVSNet's own conversions from COLMAP write them; they refer to the image files
as stored (the image size comes from the file). The depth line only feeds View.depth_range (for
the initial depth): with two numbers the range is DEPTH_MIN + DEPTH_INTERVAL * (192 - 1), 192
being MVSNet's default number of planes.

pair.txt::

    N                        number of references
    ref_id                   then, for each reference:
    M src_id score src_id score ...

Its ids index the views in image order (for an MVSNet folder: the 8-digit ids).
pairs.txt (this project's simple form): one line per reference, "ref src1 src2 ..." by name.
"""
from __future__ import annotations

import os
import re
import shutil
from typing import Mapping, Optional, Sequence, Union

import numpy as np

from ..errors import DelsError
from ..scene import Scene, View
from .images import image_size

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
MVSNET_DEFAULT_NUM_DEPTHS = 192

Names = Union[Sequence[str], Mapping[int, str]]


def _lookup(names: Names, idx: int, path: str, line: int) -> str:
    try:
        if isinstance(names, Mapping):
            return names[idx]
        if idx < 0:
            raise IndexError
        return names[idx]
    except (KeyError, IndexError):
        raise DelsError(f"{path}:{line}: view index {idx} does not exist "
                        f"({len(names)} views)") from None


def read_pair_txt(path: str, names: Names) -> dict[str, list[str]]:
    """MVSNet pair.txt -> {reference name: [source names, best first]}.

    names: view names in image order (index i -> names[i]), or {view id: name}.
    """
    try:
        with open(path) as f:
            lines = [ln.split() for ln in f.read().splitlines()]
    except OSError as e:
        raise DelsError(f"cannot read {path}: {e.strerror or e}") from None
    rows = [(i + 1, toks) for i, toks in enumerate(lines) if toks]

    def ints(toks, lineno, what):
        try:
            return [int(t) for t in toks]
        except ValueError:
            raise DelsError(f"{path}:{lineno}: expected {what}, got '{' '.join(toks)}'") from None

    if not rows:
        raise DelsError(f"{path} is empty")
    n = ints(rows[0][1][:1], rows[0][0], "the number of references")[0]
    if len(rows) < 1 + 2 * n:
        raise DelsError(f"{path}: says {n} references but has only {(len(rows) - 1) // 2}")
    pairs: dict[str, list[str]] = {}
    for r in range(n):
        ln_ref, toks_ref = rows[1 + 2 * r]
        ln_src, toks_src = rows[2 + 2 * r]
        ref = _lookup(names, ints(toks_ref[:1], ln_ref, "a view index")[0], path, ln_ref)
        m = ints(toks_src[:1], ln_src, "the number of sources")[0]
        if len(toks_src) < 1 + 2 * m:
            raise DelsError(f"{path}:{ln_src}: says {m} sources but lists "
                            f"{(len(toks_src) - 1) // 2}")
        src_ids = ints(toks_src[1:1 + 2 * m:2], ln_src, "source view indices")
        try:
            [float(t) for t in toks_src[2:2 + 2 * m:2]]
        except ValueError:
            raise DelsError(f"{path}:{ln_src}: bad score in '{' '.join(toks_src)}'") from None
        pairs[ref] = [_lookup(names, i, path, ln_src) for i in src_ids]
    return pairs


def read_pairs_list(path: str, names: Optional[Sequence[str]] = None) -> dict[str, list[str]]:
    """pairs.txt: "ref src1 src2 ..." by image name, one reference per line ('#' comments).

    names: when given, every name must be one of them (DelsError otherwise).
    """
    try:
        with open(path) as f:
            text = f.read()
    except OSError as e:
        raise DelsError(f"cannot read {path}: {e.strerror or e}") from None
    known = set(names) if names is not None else None
    pairs: dict[str, list[str]] = {}
    for lineno, ln in enumerate(text.splitlines(), 1):
        toks = ln.split("#", 1)[0].split()
        if not toks:
            continue
        if known is not None:
            for t in toks:
                if t not in known:
                    raise DelsError(f"{path}:{lineno}: unknown image '{t}'")
        pairs[toks[0]] = toks[1:]
    if not pairs:
        raise DelsError(f"{path} lists no reference images")
    return pairs


def read_pairs(path: str, names: Names) -> dict[str, list[str]]:
    """Either format: MVSNet pair.txt (starts with a count) or the by-name list."""
    try:
        with open(path) as f:
            first = next((ln.split() for ln in f if ln.split() and not ln.startswith("#")), None)
    except OSError as e:
        raise DelsError(f"cannot read {path}: {e.strerror or e}") from None
    if first is None:
        raise DelsError(f"{path} is empty")
    if len(first) == 1 and re.fullmatch(r"\d+", first[0]):
        return read_pair_txt(path, names)
    seq = list(names.values()) if isinstance(names, Mapping) else list(names)
    return read_pairs_list(path, seq)


def read_cam_txt(path: str) -> tuple[np.ndarray, np.ndarray, Optional[tuple[float, float]]]:
    """(cam_from_world [4, 4], K [3, 3], depth range (min, max) or None) of an MVSNet cam file."""
    try:
        with open(path) as f:
            lines = [ln.strip() for ln in f.read().splitlines()]
    except OSError as e:
        raise DelsError(f"cannot read camera file {path}: {e.strerror or e}") from None

    def block(key: str, rows: int) -> tuple[np.ndarray, int]:
        try:
            i = next(k for k, ln in enumerate(lines) if ln.lower() == key)
        except StopIteration:
            raise DelsError(f"camera file {path} has no '{key}' block") from None
        vals = []
        j = i + 1
        while len(vals) < rows and j < len(lines):
            if lines[j]:
                vals.append(lines[j].split())
            j += 1
        try:
            m = np.array(vals, dtype=np.float64)
        except ValueError:
            m = None
        if m is None or m.shape != (rows, rows) or not np.all(np.isfinite(m)):
            raise DelsError(f"camera file {path}: '{key}' must be {rows}x{rows} numbers")
        return m, j

    E, e_end = block("extrinsic", 4)
    K, k_end = block("intrinsic", 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DelsError(f"camera file {path}: focal lengths must be positive")
    depth_range = None
    rest = [ln for ln in lines[max(e_end, k_end):] if ln]
    if rest:
        try:
            d = [float(t) for t in rest[0].split()]
        except ValueError:
            d = []
        if len(d) >= 2 and d[0] > 0:
            dmin, interval = d[0], d[1]
            if len(d) >= 4:
                dmax = d[3]
            elif len(d) == 3:
                dmax = dmin + interval * (d[2] - 1)
            else:
                dmax = dmin + interval * (MVSNET_DEFAULT_NUM_DEPTHS - 1)
            if dmax > dmin:
                depth_range = (float(dmin), float(dmax))
    R = E[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise DelsError(f"camera file {path}: the extrinsic rotation is not a rotation")
    return E, K, depth_range


def _view_id(stem: str) -> Optional[int]:
    return int(stem) if re.fullmatch(r"\d+", stem) else None


def read_mvsnet(root: str) -> Scene:
    """Read an MVSNet-style folder (images/, cams/, optional pair.txt) into a Scene.

    Views are named by their image file name ('00000000.jpg'), in view-id order; Scene.pairs
    comes from pair.txt when present. No sparse points (the depth line, when present, becomes
    View.depth_range).
    """
    if not os.path.isdir(root):
        raise DelsError(f"MVSNet folder not found: {root}")
    img_dir, cam_dir = os.path.join(root, "images"), os.path.join(root, "cams")
    for d in (img_dir, cam_dir):
        if not os.path.isdir(d):
            raise DelsError(f"MVSNet folder {root} has no {os.path.basename(d)}/ folder")
    files = sorted(f for f in os.listdir(img_dir) if f.lower().endswith(IMAGE_EXTS))
    if not files:
        raise DelsError(f"no images in {img_dir}")
    entries = []
    for f in files:
        stem = os.path.splitext(f)[0]
        vid = _view_id(stem)
        if vid is None:
            raise DelsError(f"image {os.path.join(img_dir, f)} is not named by a view id "
                            "(like 00000000.jpg)")
        entries.append((vid, f, stem))
    entries.sort()
    ids = [e[0] for e in entries]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise DelsError(f"{img_dir} has several images for view id {dup}")

    views = []
    for vid, f, stem in entries:
        cam_path = os.path.join(cam_dir, f"{stem}_cam.txt")
        if not os.path.isfile(cam_path):
            alt = os.path.join(cam_dir, f"{vid:08d}_cam.txt")
            if not os.path.isfile(alt):
                raise DelsError(f"camera file not found: {cam_path} (for image {f})")
            cam_path = alt
        E, K, depth_range = read_cam_txt(cam_path)
        path = os.path.join(img_dir, f)
        w, h = image_size(path)
        views.append(View(name=f, K=K, cam_from_world=E, width=w, height=h, image_path=path,
                          depth_range=depth_range))
    scene = Scene(views=views)
    pair_path = os.path.join(root, "pair.txt")
    if os.path.isfile(pair_path):
        scene.pairs = read_pair_txt(pair_path, {vid: f for vid, f, _ in entries})
    return scene


def _depth_line(v: View) -> Optional[str]:
    rng = v.depth_range
    if rng is None:
        d = v.point_depths()
        d = d[d > 0]
        if len(d) >= 2 and d.max() > d.min():
            rng = (float(d.min()), float(d.max()))
    if rng is None:
        return None
    n = MVSNET_DEFAULT_NUM_DEPTHS
    return f"{rng[0]:.17g} {(rng[1] - rng[0]) / (n - 1):.17g} {n} {rng[1]:.17g}"


def write_mvsnet(scene: Scene, root: str, num_sources: int = 10) -> list[str]:
    """Write the scene as an MVSNet folder; returns the written image names in view-id order.

    Images are copied from image_path (same extension) or, when only in memory, written as PNG.
    pair.txt: scene.pairs when set, else `view_selection.select_sources` with num_sources; the
    score column holds descending ranks (MVSNet readers ignore its values).
    """
    import cv2

    img_dir, cam_dir = os.path.join(root, "images"), os.path.join(root, "cams")
    os.makedirs(img_dir, exist_ok=True)
    os.makedirs(cam_dir, exist_ok=True)
    fmt = "{:.17g}".format
    out_names = []
    for i, v in enumerate(scene.views):
        stem = f"{i:08d}"
        if v.image is not None:
            name = stem + ".png"
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(v.image[:, :, ::-1]))
            if not ok:
                raise DelsError(f"cannot encode the image of view '{v.name}'")
            buf.tofile(os.path.join(img_dir, name))
        elif v.image_path and os.path.isfile(v.image_path):
            ext = os.path.splitext(v.image_path)[1].lower() or ".png"
            name = stem + ext
            shutil.copyfile(v.image_path, os.path.join(img_dir, name))
        else:
            raise DelsError(f"image not found for view '{v.name}': {v.image_path}")
        out_names.append(name)
        lines = ["extrinsic"]
        lines += [" ".join(fmt(x) for x in row) for row in np.asarray(v.cam_from_world)]
        lines += ["", "intrinsic"]
        lines += [" ".join(fmt(x) for x in row) for row in np.asarray(v.K)]
        dl = _depth_line(v)
        if dl:
            lines += ["", dl]
        with open(os.path.join(cam_dir, f"{stem}_cam.txt"), "w") as f:
            f.write("\n".join(lines) + "\n")

    index = {v.name: i for i, v in enumerate(scene.views)}
    if scene.pairs is not None:
        pairs = {r: [s for s in srcs if s in index and s != r]
                 for r, srcs in scene.pairs.items() if r in index}
    else:
        from ..view_selection import select_sources
        pairs = {v.name: select_sources(scene, v.name, num_sources) for v in scene.views}
    with open(os.path.join(root, "pair.txt"), "w") as f:
        f.write(f"{len(pairs)}\n")
        for r, srcs in pairs.items():
            f.write(f"{index[r]}\n{len(srcs)}"
                    + "".join(f" {index[s]} {len(srcs) - k}" for k, s in enumerate(srcs)) + "\n")
    return out_names
