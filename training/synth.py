"""Synthetic multi-view scenes with exact ground-truth depth, for training and testing DELS-MVS.

Pure numpy + OpenCV; textures come from the photographs that ship inside scikit-image
(`skimage.data`) and from procedural generators. No Blender, no GPU. Every scene is a
deterministic function of its seed (and of the keyword arguments of `make_scene`).

Conventions (the same as `dels_blender.core.scene`):
- cameras in OpenCV axes: x right, y down, z forward; `cam_from_world` is a [4, 4] float64 matrix;
- pixel centres: the first pixel's centre is at (0.5, 0.5), so pixel (column i, row j) has its
  centre at u = i + 0.5, v = j + 0.5 in the coordinates K maps to (COLMAP's convention);
- depth is z along the camera axis (not the distance along the ray), float32, for every pixel
  (each scene has a closed background: a room or ground plus sky dome), 0 only where no surface
  was hit (does not happen with the built-in backgrounds).

How a scene is made: analytic primitives (slanted rectangles and discs, boxes, ellipsoids,
cylinders, tori, smooth height fields, low-poly random meshes, thin rods and lattice fences)
are ray cast exactly (quadratics, slabs, sphere tracing and bisection for tori and height
fields, Moller-Trumbore for meshes), one ray through each pixel centre. Textures are functions
of the 3D surface point in each object's own frame (planar, box, cylindrical, toroidal or
triplanar mapping, mip-mapped), so every view sees the same surface. Shading is Lambertian
under directional and point lights shared by all views, with a shadow map of the key light,
and optionally a weak specular term. Each view then gets its own exposure, white balance,
vignetting, blur, sensor noise and JPEG compression. The whole scene (cameras included) is
finally scaled by a log-uniform factor so that the reference depths span anything from 0.3 m to
500 m.

Seeds: training uses seeds in `TRAIN_SEEDS` (0 .. 9 999 999); the held-out validation split is
`VALIDATION_SEEDS` (10 000 000 and up), which training must never use.

API: `make_scene(seed, num_views, width, height, ...) -> SynthScene`, `iter_scenes(seed0, n,
split=None|"train"|"val")`, `write_scene_colmap(scene, out_dir)`, `contact_sheet(scene)`.

CLI:
    python -m training.synth --out DIR --seed 3 --views 5 --width 640 --height 480 --preview
    python -m training.synth --bench 30 --width 160 --height 128      # seconds per scene
"""
from __future__ import annotations

import argparse
import functools
import math
import os
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Sequence

import cv2
import numpy as np

VALIDATION_SEED_START = 10_000_000
TRAIN_SEEDS = range(0, VALIDATION_SEED_START)
VALIDATION_SEEDS = range(VALIDATION_SEED_START, VALIDATION_SEED_START + 1000)

_EPS_T = 1e-7  # smallest accepted ray parameter (canonical units)


def is_validation_seed(seed: int) -> bool:
    return int(seed) >= VALIDATION_SEED_START


# ----------------------------------------------------------------------------------------------
# Public data structures
# ----------------------------------------------------------------------------------------------


@dataclass
class SynthView:
    """One rendered view.

    image: [H, W, 3] uint8 RGB.  depth: [H, W] float32, z in the camera (metres).
    K: [3, 3] float64, pixel-centre convention (first pixel centre at (0.5, 0.5)).
    cam_from_world: [4, 4] float64, OpenCV axes.
    sky: [H, W] bool, True where the pixel sees the sky dome (a real, view-consistent surface,
      but far: its depth may exceed the scene's depth range).
    """

    name: str
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    sky: Optional[np.ndarray] = None  # [H, W] bool: pixels on the far sky dome (outdoor scenes)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def world_from_cam(self) -> np.ndarray:
        return _inv_T(self.cam_from_world)

    def projection_center(self) -> np.ndarray:
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t


@dataclass
class SynthScene:
    """A multi-view scene; view 0 is the reference, the others are its sources.

    seed: the seed it was made from.  views: the rendered views.
    scale: metres per canonical unit (the random global scale factor).
    overlap: [V] share of the reference's pixels that view v sees too (1.0 for view 0).
    info: a small dict describing how the scene was made (object kinds, background, ...).
    """

    seed: int
    views: list[SynthView]
    scale: float
    overlap: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def width(self) -> int:
        return self.views[0].width

    @property
    def height(self) -> int:
        return self.views[0].height

    @property
    def images(self) -> np.ndarray:
        """[V, H, W, 3] uint8."""
        return np.stack([v.image for v in self.views])

    @property
    def depths(self) -> np.ndarray:
        """[V, H, W] float32."""
        return np.stack([v.depth for v in self.views])

    @property
    def Ks(self) -> np.ndarray:
        """[V, 3, 3] float64."""
        return np.stack([v.K for v in self.views])

    @property
    def cam_from_worlds(self) -> np.ndarray:
        """[V, 4, 4] float64."""
        return np.stack([v.cam_from_world for v in self.views])

    def to_core_scene(self):
        """The scene as a `dels_blender.core.scene.Scene` (images in memory, view 0 first)."""
        from dels_blender.core.scene import Scene, View  # lazy: training must not need it

        views = [View(name=v.name, K=v.K.copy(), cam_from_world=v.cam_from_world.copy(),
                      width=v.width, height=v.height, image=v.image) for v in self.views]
        names = [v.name for v in views]
        return Scene(views=views, pairs={names[0]: names[1:]})


# ----------------------------------------------------------------------------------------------
# Small geometry helpers
# ----------------------------------------------------------------------------------------------


def _normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, 1e-300)


def _inv_K(K: np.ndarray) -> np.ndarray:
    """Inverse of an upper-triangular intrinsics matrix (closed form: no LAPACK call)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    return np.array([[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
                     [0.0, 1 / fy, -cy / fy],
                     [0.0, 0.0, 1.0]])


def _inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = _normalize(rng.normal(size=4))
    return _quat_to_rot(q)


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz) with qw >= 0 of a rotation matrix (Shepperd's method)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis: np.ndarray, a: float) -> np.ndarray:
    axis = _normalize(np.asarray(axis, float))
    x, y, z = axis
    c, s, C = math.cos(a), math.sin(a), 1 - math.cos(a)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _frame_from_z(zdir: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A rotation whose third column is zdir (random spin about it)."""
    z = _normalize(np.asarray(zdir, float))
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = _normalize(np.cross(a, z))
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    return R @ _rot_z(rng.uniform(0, 2 * math.pi))


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """cam_from_world [4, 4] (OpenCV axes) of a camera at `center` looking at `target`.

    `up` is the world's up direction (image rows point against it); `roll` in radians turns the
    camera about its optical axis.
    """
    center = np.asarray(center, float)
    z = _normalize(np.asarray(target, float) - center)
    up = np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along up: pick any right vector
        x = np.cross(z, np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0]))
    x = _normalize(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


# ----------------------------------------------------------------------------------------------
# Ray bundles (one ray per pixel centre)
# ----------------------------------------------------------------------------------------------


class _PerspectiveRays:
    """Rays of a pinhole camera; directions are scaled so that their camera z is 1 (t = depth)."""

    def __init__(self, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int):
        self.K = K
        self.T = cam_from_world
        self.R = cam_from_world[:3, :3]
        self.t = cam_from_world[:3, 3]
        self.C = -self.R.T @ self.t
        self.H, self.W = height, width
        u = np.arange(width) + 0.5
        v = np.arange(height) + 0.5
        uu, vv = np.meshgrid(u, v)
        pix = np.stack([uu, vv, np.ones_like(uu)], -1)
        dc = pix @ _inv_K(K).T
        dc = dc / dc[..., 2:3]
        self.d = dc @ self.R  # world directions, [H, W, 3]
        self.o = self.C[None, :]
        self.dnorm = np.linalg.norm(self.d, axis=-1)
        self.pix_per_z = 0.5 * (K[0, 0] + K[1, 1])  # pixel footprint = z / f

    def rays(self, reg):
        y0, y1, x0, x1 = reg
        return self.o, self.d[y0:y1, x0:x1].reshape(-1, 3)

    def project(self, pts: np.ndarray):
        pc = pts @ self.R.T + self.t
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[0, 0] * pc[:, 0] / z + self.K[0, 1] * pc[:, 1] / z + self.K[0, 2]
            v = self.K[1, 1] * pc[:, 1] / z + self.K[1, 2]
        return u, v, z > 1e-9

    def region(self, pts: Optional[np.ndarray]):
        """Pixel rectangle (y0, y1, x0, x1) covering the projection of convex hull(pts)."""
        full = (0, self.H, 0, self.W)
        if pts is None:
            return full
        u, v, ok = self.project(pts)
        if not ok.all():
            return full
        x0 = max(int(math.ceil(u.min() - 0.5)), 0)
        x1 = min(int(math.floor(u.max() - 0.5)) + 1, self.W)
        y0 = max(int(math.ceil(v.min() - 0.5)), 0)
        y1 = min(int(math.floor(v.max() - 0.5)) + 1, self.H)
        if x0 >= x1 or y0 >= y1:
            return None
        return (y0, y1, x0, x1)


class _OrthoRays:
    """Parallel rays along `direction` on a square grid (for the shadow map)."""

    def __init__(self, direction: np.ndarray, center: np.ndarray, radius: float, res: int):
        self.L = _normalize(np.asarray(direction, float))
        a = np.array([0, 0, 1.0]) if abs(self.L[2]) < 0.9 else np.array([1.0, 0, 0])
        self.e1 = _normalize(np.cross(self.L, a))
        self.e2 = np.cross(self.L, self.e1)
        self.center = np.asarray(center, float)
        self.radius = float(radius)
        self.H = self.W = int(res)
        self.texel = 2 * radius / res
        self.origin = self.center - self.L * (3 * radius)
        c = (np.arange(res) + 0.5) * self.texel - radius
        xx, yy = np.meshgrid(c, c)
        self.o = self.origin + xx[..., None] * self.e1 + yy[..., None] * self.e2
        self.d = np.broadcast_to(self.L, self.o.shape)
        self.dnorm = np.ones((res, res))

    def rays(self, reg):
        y0, y1, x0, x1 = reg
        o = self.o[y0:y1, x0:x1].reshape(-1, 3)
        return o, np.broadcast_to(self.L, o.shape)

    def project(self, pts: np.ndarray):
        q = pts - self.center
        u = (q @ self.e1 + self.radius) / self.texel
        v = (q @ self.e2 + self.radius) / self.texel
        z = (pts - self.origin) @ self.L
        return u, v, np.ones(len(pts), bool)

    def region(self, pts):
        full = (0, self.H, 0, self.W)
        if pts is None:
            return full
        u, v, _ = self.project(pts)
        x0 = max(int(math.ceil(u.min() - 0.5)), 0)
        x1 = min(int(math.floor(u.max() - 0.5)) + 1, self.W)
        y0 = max(int(math.ceil(v.min() - 0.5)), 0)
        y1 = min(int(math.floor(v.max() - 0.5)) + 1, self.H)
        if x0 >= x1 or y0 >= y1:
            return None
        return (y0, y1, x0, x1)


# ----------------------------------------------------------------------------------------------
# Materials and textures
# ----------------------------------------------------------------------------------------------


@dataclass
class _Material:
    tex: int                 # index into the scene's texture bank
    scale: float             # texels per canonical unit
    rot: np.ndarray          # [2, 2] rotation of the texture on the surface
    offset: np.ndarray       # [2] texel offset
    tint: np.ndarray         # [3] multiplies the texture
    spec: float = 0.0        # Blinn-Phong strength (0 = pure Lambertian)
    shin: float = 30.0
    emissive: bool = False


_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera",
           "text", "coins", "moon", "page", "hubble_deep_field", "immunohistochemistry", "retina",
           "colorwheel", "logo", "clock", "cell", "horse", "motorcycle")


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> Optional[np.ndarray]:
    """A skimage.data photograph as float32 linear RGB in [0, 1], longest side <= 512."""
    try:
        import skimage.data as sd

        if name == "motorcycle":
            img = sd.stereo_motorcycle()[0]
        else:
            img = getattr(sd, name)()
    except Exception:  # missing data file or skimage: the generator falls back to noise
        return None
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, 2)
    img = img[..., :3].astype(np.float32)
    img /= 255.0 if img.max() > 1.5 else 1.0
    s = 512.0 / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img ** 2.2)  # sRGB-ish to linear


def _value_noise(rng, size: int, octaves: int, base: int, channels: int, persistence: float = 0.5):
    out = np.zeros((size, size, channels), np.float32)
    amp, tot = 1.0, 0.0
    n = base
    for _ in range(octaves):
        g = rng.random((n, n, channels), dtype=np.float32)
        g = np.concatenate([g, g[:1]], 0)  # periodic before upsampling
        g = np.concatenate([g, g[:, :1]], 1)
        up = cv2.resize(g, (size + size // n, size + size // n), interpolation=cv2.INTER_CUBIC)
        up = up[:size, :size]
        out += amp * up.reshape(size, size, channels)
        tot += amp
        amp *= persistence
        n *= 2
        if n > size:
            break
    return out / tot


def _random_colors(rng, k: int) -> np.ndarray:
    c = rng.random((k, 3)) ** 1.5
    return (0.05 + 0.9 * c).astype(np.float32)


def _make_texture(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    """[size, size, 3] float32 linear albedo."""
    T = size
    if kind == "photo":
        name = _PHOTOS[rng.integers(len(_PHOTOS))]
        img = _photo(name)
        if img is None:
            kind = "noise"
        else:
            h, w = img.shape[:2]
            c = int(min(h, w) * rng.uniform(0.35, 1.0))
            y0 = rng.integers(0, h - c + 1)
            x0 = rng.integers(0, w - c + 1)
            crop = img[y0:y0 + c, x0:x0 + c]
            tex = cv2.resize(crop, (T, T), interpolation=cv2.INTER_AREA if c > T else cv2.INTER_LINEAR)
            if rng.random() < 0.5:
                tex = tex[:, ::-1]
            tex = np.rot90(tex, rng.integers(4))
            if rng.random() < 0.25:  # mix with coloured noise
                n = _value_noise(rng, T, 4, 4, 3)
                tex = tex * (0.5 + n)
            return np.ascontiguousarray(tex, np.float32)
    if kind == "noise":
        base = int(rng.choice([2, 4, 8, 16]))
        n = _value_noise(rng, T, int(rng.integers(2, 6)), base, 1, rng.uniform(0.35, 0.7))[..., 0]
        n = (n - n.min()) / max(n.max() - n.min(), 1e-6)
        if rng.random() < 0.3:  # marble-like
            n = 0.5 + 0.5 * np.sin(n * rng.uniform(6, 25))
        c = _random_colors(rng, 2)
        tex = c[0] * (1 - n[..., None]) + c[1] * n[..., None]
        if rng.random() < 0.5:
            tex *= 0.7 + 0.6 * _value_noise(rng, T, 3, 16, 3)
        return tex.astype(np.float32)
    if kind in ("stripes", "checker", "grid"):
        yy, xx = np.mgrid[0:T, 0:T].astype(np.float32) / T
        f = float(rng.integers(2, 16))  # whole periods: tiles seamlessly
        c = _random_colors(rng, 2)
        if kind == "stripes":
            a = rng.integers(0, 3)
            s = {0: xx, 1: yy, 2: (xx + yy) / 2}[int(a)] * f
            m = 0.5 + 0.5 * np.sin(2 * np.pi * s)
            if rng.random() < 0.6:
                m = (m > rng.uniform(0.2, 0.8)).astype(np.float32)
        elif kind == "checker":
            m = ((np.floor(xx * f) + np.floor(yy * f)) % 2).astype(np.float32)
        else:
            w = rng.uniform(0.05, 0.3)
            m = (((xx * f) % 1 < w) | ((yy * f) % 1 < w)).astype(np.float32)
        tex = c[0] * (1 - m[..., None]) + c[1] * m[..., None]
        tex *= 0.85 + 0.3 * _value_noise(rng, T, 3, 8, 1)
        return tex.astype(np.float32)
    if kind == "weak":
        c = _random_colors(rng, 1)[0]
        n = _value_noise(rng, T, 3, int(rng.choice([2, 4, 8])), 1)
        amp = rng.uniform(0.0, 0.06)
        return (c * (1 - amp + 2 * amp * n)).astype(np.float32)
    if kind == "repetitive":
        p = int(rng.choice([8, 16, 32]))
        tile = _value_noise(rng, p, 2, 2, 3)
        if rng.random() < 0.5:
            tile = (tile > 0.5).astype(np.float32) * 0.7 + 0.15
        c = _random_colors(rng, 1)[0]
        tex = np.tile(tile, (T // p, T // p, 1)) * c * 1.5
        return tex.astype(np.float32)
    if kind == "sky":  # blue, overcast or sunset sky with clouds (emissive, no jitter)
        u = rng.random()
        if u < 0.65:
            base = np.array([0.25, 0.45, 0.95]) * np.exp(rng.normal(0, 0.12, 3))
        elif u < 0.85:
            base = np.full(3, rng.uniform(0.5, 0.85)) * np.exp(rng.normal(0, 0.04, 3))
        else:
            base = np.array([1.0, 0.55, 0.3]) * np.exp(rng.normal(0, 0.12, 3))
        n = _value_noise(rng, T, 5, int(rng.choice([2, 4])), 1, rng.uniform(0.45, 0.65))[..., 0]
        n = (n - n.min()) / max(n.max() - n.min(), 1e-6)
        th = rng.uniform(0.3, 0.8)
        c = np.clip((n - th) / rng.uniform(0.1, 0.35), 0, 1)[..., None]
        cloud = np.full(3, rng.uniform(0.75, 1.0)) * (0.8 + 0.2 * n[..., None])
        tex = base * (1 - c) + cloud * c
        return np.clip(tex, 0.02, 1.0).astype(np.float32)
    if kind == "blobs":
        c = _random_colors(rng, 1)[0]
        tex = np.empty((T, T, 3), np.float32)
        tex[:] = c
        for _ in range(int(rng.integers(10, 80))):
            col = tuple(float(x) for x in _random_colors(rng, 1)[0])
            ctr = (int(rng.integers(T)), int(rng.integers(T)))
            r = int(rng.integers(2, max(3, T // 6)))
            if rng.random() < 0.5:
                cv2.circle(tex, ctr, r, col, -1, lineType=cv2.LINE_AA)
            else:
                cv2.rectangle(tex, ctr, (ctr[0] + r, ctr[1] + int(rng.integers(2, r + 3))), col, -1)
        return tex
    raise ValueError(kind)


_TEX_KINDS = ("photo", "noise", "stripes", "checker", "grid", "weak", "repetitive", "blobs")
_TEX_PROBS = np.array([0.45, 0.17, 0.06, 0.04, 0.03, 0.09, 0.08, 0.08])


def _color_jitter(rng, tex: np.ndarray) -> np.ndarray:
    """Hue rotation, saturation, contrast and brightness changes; optional greyscale."""
    g = tex.mean(-1, keepdims=True)
    if rng.random() < 0.1:
        tex = np.repeat(g, 3, -1)
    else:
        sat = rng.uniform(0.4, 1.4)
        tex = g + sat * (tex - g)
        a = rng.uniform(-math.pi, math.pi) if rng.random() < 0.6 else 0.0
        if a:
            k = np.ones(3) / math.sqrt(3)
            tex = tex @ _rot_axis(k, a).T.astype(np.float32)
    m = float(tex.mean())
    tex = m + rng.uniform(0.6, 1.4) * (tex - m)
    tex = tex * rng.uniform(0.6, 1.5)
    return np.clip(tex, 0.02, 0.95).astype(np.float32)


def _mipmaps(tex: np.ndarray) -> list:
    levels = [np.ascontiguousarray(tex, np.float32)]
    while levels[-1].shape[0] > 8:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _remap_points(img: np.ndarray, x: np.ndarray, y: np.ndarray, **border) -> np.ndarray:
    """cv2.remap (bilinear) of img at M points (x, y), flat: [M] or [M, channels]. The points are laid
    out as maps of 512 columns, cut into pieces of fewer than SHRT_MAX rows (remap's limit, which
    large renders exceed)."""
    x, y = np.asarray(x, np.float32).ravel(), np.asarray(y, np.float32).ravel()
    M, cols, step = x.size, 512, 32000
    rows = -(-M // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:M], my[:M] = x, y
    mx, my = mx.reshape(rows, cols), my.reshape(rows, cols)
    pieces = [cv2.remap(img, mx[r:r + step], my[r:r + step], cv2.INTER_LINEAR, **border)
              for r in range(0, rows, step)]
    out = np.concatenate(pieces, 0) if pieces else np.zeros((0, cols) + img.shape[2:], img.dtype)
    return out.reshape((rows * cols,) + img.shape[2:])[:M]


def _sample_level(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of img at (x, y) (integer = texel centre), mirrored outside."""
    return _remap_points(img, x, y, borderMode=cv2.BORDER_REFLECT)


def _sample_mip(mips: list, x: np.ndarray, y: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear samples; x, y in level-0 texel units (mirror-tiled), lod = log2(texels/pixel)."""
    T = mips[0].shape[0]
    # mirror tiling, fold around the outer edges of the border texels (-0.5 and T - 0.5)
    xm = np.mod(x + 0.5, 2 * T)
    ym = np.mod(y + 0.5, 2 * T)
    xm = np.where(xm > T, 2 * T - xm, xm)
    ym = np.where(ym > T, 2 * T - ym, ym)
    L = len(mips)
    lod = np.clip(lod, 0, L - 1)
    l0 = np.floor(lod).astype(np.int32)
    if L == 1:
        return _sample_level(mips[0], xm - 0.5, ym - 0.5)
    out = np.empty((len(x), 3), np.float32)
    for lv in np.unique(l0):
        sel = np.nonzero(l0 == lv)[0]
        xs, ys = xm[sel], ym[sel]
        s = 2.0 ** lv
        a = _sample_level(mips[lv], xs / s - 0.5, ys / s - 0.5)
        if lv + 1 < L:
            b = _sample_level(mips[lv + 1], xs / (2 * s) - 0.5, ys / (2 * s) - 0.5)
            f = (lod[sel] - lv).astype(np.float32)[:, None]
            a = a + f * (b - a)
        out[sel] = a
    return out


# ----------------------------------------------------------------------------------------------
# Primitives. Each lives in a local frame: world = c + A @ local, A = R @ diag(s).
# intersect(o, d) works in local coordinates and returns (t, aux) with t = inf for misses;
# t is the ray parameter of the world ray (invariant under the affine map).
# surface(p, aux) returns the local (unnormalised) normal, the texture coordinate sets
# [(weight, u, v)] in metric units of the object's rotated frame, and a material index or None.
# ----------------------------------------------------------------------------------------------


class _Prim:
    kind = "prim"
    background = False   # room, sky dome, ground: full-image region, not shadow casters
    infinite = False

    def __init__(self, R, s, c, materials, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0)):
        self.R = np.asarray(R, float)
        self.s = np.asarray(s, float)
        self.c = np.asarray(c, float)
        self.A = self.R * self.s[None, :]
        self.Ainv = (self.R / self.s[None, :]).T
        self.materials = materials if isinstance(materials, list) else [materials]
        self.lo = np.asarray(lo, float)
        self.hi = np.asarray(hi, float)

    # -- bounds ---------------------------------------------------------------------------
    def corners(self) -> Optional[np.ndarray]:
        if self.infinite:
            return None
        b = np.array([[x, y, z] for x in (self.lo[0], self.hi[0]) for y in (self.lo[1], self.hi[1])
                      for z in (self.lo[2], self.hi[2])])
        return self.c + b @ self.A.T

    def bounding_sphere(self):
        cs = self.corners()
        mid = cs.mean(0)
        return mid, float(np.linalg.norm(cs - mid, axis=1).max())

    def distance_to(self, p: np.ndarray) -> float:
        """Lower bound-ish distance from world point p to the object's local box (metric)."""
        q = self.Ainv @ (np.asarray(p, float) - self.c)
        r = q - np.clip(q, self.lo, self.hi)
        return float(np.linalg.norm(self.A @ r))

    # -- casting --------------------------------------------------------------------------
    def cast_into(self, bundle, k: int, zbuf, idbuf, auxbuf):
        reg = bundle.region(None if self.background else self.corners())
        if reg is None:
            return
        o, d = bundle.rays(reg)
        ol = (o - self.c) @ self.Ainv.T
        dl = d @ self.Ainv.T
        t, aux = self.intersect(ol, dl)
        y0, y1, x0, x1 = reg
        t = np.broadcast_to(t, (len(d),)).reshape(y1 - y0, x1 - x0)
        zb = zbuf[y0:y1, x0:x1]
        m = t < zb
        zb[m] = t[m]
        idbuf[y0:y1, x0:x1][m] = k
        if aux is not None:
            auxbuf[y0:y1, x0:x1][m] = aux.reshape(y1 - y0, x1 - x0)[m]

    def intersect(self, o, d):
        raise NotImplementedError

    def surface(self, p, aux):
        raise NotImplementedError

    # -- texture coordinate helpers -------------------------------------------------------
    def _triplanar(self, p, n):
        pm = p * self.s
        nm = np.abs(n / self.s) + 1e-9
        nm = nm / nm.sum(1, keepdims=True)
        w = nm ** 4
        w /= w.sum(1, keepdims=True)
        return [(w[:, 0], pm[:, 1], pm[:, 2]), (w[:, 1], pm[:, 0], pm[:, 2]), (w[:, 2], pm[:, 0], pm[:, 1])]


def _solve_quadratic(a, b, c, want_far=False):
    """Smallest root > _EPS_T of a t^2 + 2 b t + c (or the far root); inf where none."""
    disc = b * b - a * c
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-b - sq) / a
        t2 = (-b + sq) / a
    if want_far:
        t = np.where(t2 > _EPS_T, t2, np.inf)
    else:
        t = np.where(t1 > _EPS_T, t1, np.where(t2 > _EPS_T, t2, np.inf))
    return np.where(ok, t, np.inf), t1, t2


class _Rect(_Prim):
    """Plane z = 0 of the local frame: |x|, |y| <= 1 (rect), x^2 + y^2 <= 1 (disc) or unbounded.

    lattice=(period, bar_x, bar_y, phase_x, phase_y) turns it into a fence: only bars of width
    bar_* (metric) every `period` are solid.
    """

    kind = "rect"

    def __init__(self, R, s, c, materials, shape="rect", lattice=None, infinite=False):
        super().__init__(R, s, c, materials, lo=(-1, -1, -1e-3), hi=(1, 1, 1e-3))
        self.shape = shape
        self.lattice = lattice
        self.infinite = infinite
        if infinite:
            self.background = True
            self.kind = "ground"
        elif lattice is not None:
            self.kind = "fence"
        elif shape == "disc":
            self.kind = "disc"

    def intersect(self, o, d):
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[:, 2] / dz
        t = np.where(np.isfinite(t) & (t > _EPS_T), t, np.inf)
        if self.infinite:
            return t, None
        x = o[:, 0] + t * d[:, 0]
        y = o[:, 1] + t * d[:, 1]
        if self.shape == "disc":
            ok = x * x + y * y <= 1
        else:
            ok = (np.abs(x) <= 1) & (np.abs(y) <= 1)
        if self.lattice is not None:
            per, bx, by, px, py = self.lattice
            with np.errstate(invalid="ignore"):
                fx = np.mod(x * self.s[0] + px, per)
                fy = np.mod(y * self.s[1] + py, per)
            ok &= (fx < bx) | (fy < by)
        return np.where(ok, t, np.inf), None

    def surface(self, p, aux):
        n = np.zeros_like(p)
        n[:, 2] = 1
        one = np.ones(len(p))
        return n, [(one, p[:, 0] * self.s[0], p[:, 1] * self.s[1])], None


class _Box(_Prim):
    """Local cube [-1, 1]^3. inside=True: the ray starts inside (a room); the exit is taken."""

    kind = "box"

    def __init__(self, R, s, c, materials, inside=False):
        super().__init__(R, s, c, materials)
        self.inside = inside
        if inside:
            self.background = True
            self.kind = "room"

    def intersect(self, o, d):
        dd = np.where(np.abs(d) < 1e-15, 1e-15, d)
        inv = 1.0 / dd
        ta = (-1 - o) * inv
        tb = (1 - o) * inv
        tmin = np.minimum(ta, tb).max(1)
        tmax = np.maximum(ta, tb).min(1)
        hit = tmax >= np.maximum(tmin, _EPS_T)
        if self.inside:
            t = tmax
        else:
            t = np.where(tmin > _EPS_T, tmin, tmax)
        return np.where(hit, t, np.inf), None

    _OTHER = np.array([[1, 2], [0, 2], [0, 1]])

    def surface(self, p, aux):
        axis = np.argmax(np.abs(p), axis=1)  # |p| = 1 on the face
        sign = np.sign(np.take_along_axis(p, axis[:, None], 1)[:, 0])
        n = np.zeros_like(p)
        n[np.arange(len(p)), axis] = sign
        pm = p * self.s
        oth = self._OTHER[axis]
        u = np.take_along_axis(pm, oth[:, :1], 1)[:, 0]
        v = np.take_along_axis(pm, oth[:, 1:], 1)[:, 0]
        mat = None
        if len(self.materials) > 1:  # room: floor, ceiling, walls
            mat = np.where(axis == 2, np.where(sign < 0, 0, 1), 2)
        else:
            # offset the texture per face so opposite faces do not look mirrored
            u = u + axis * 7.31 + (sign > 0) * 3.17
        return n, [(np.ones(len(p)), u, v)], mat


class _Sphere(_Prim):
    """Local unit sphere (an ellipsoid in the world). inside=True: the far root (a sky dome)."""

    kind = "sphere"

    def __init__(self, R, s, c, materials, inside=False):
        super().__init__(R, s, c, materials)
        self.inside = inside
        if inside:
            self.background = True
            self.kind = "sky"

    def intersect(self, o, d):
        a = (d * d).sum(1)
        b = (o * d).sum(1)
        c = (o * o).sum(1) - 1
        t, _, _ = _solve_quadratic(a, b, c, want_far=self.inside)
        return t, None

    def surface(self, p, aux):
        n = p.copy()
        if self.inside:  # sky: texture by direction, planar on the upper hemisphere
            one = np.ones(len(p))
            q = _normalize(p)
            k = 1.0 / (0.3 + np.abs(q[:, 2]))
            return -n, [(one, q[:, 0] * k * self.s[0], q[:, 1] * k * self.s[1])], None
        return n, self._triplanar(p, n), None


class _Cylinder(_Prim):
    """Local x^2 + y^2 <= 1, |z| <= 1, with caps."""

    kind = "cylinder"

    def intersect(self, o, d):
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - 1
        _, t1, t2 = _solve_quadratic(a, b, c)
        disc_ok = b * b - a * c >= 0
        best = np.full(np.broadcast(a, c).shape, np.inf)
        for tr in (t1, t2):
            z = o[:, 2] + tr * d[:, 2]
            ok = disc_ok & (tr > _EPS_T) & (np.abs(z) <= 1)
            best = np.where(ok & (tr < best), tr, best)
        with np.errstate(divide="ignore", invalid="ignore"):
            for zc in (-1.0, 1.0):
                tc = (zc - o[:, 2]) / d[:, 2]
                x = o[:, 0] + tc * d[:, 0]
                y = o[:, 1] + tc * d[:, 1]
                ok = np.isfinite(tc) & (tc > _EPS_T) & (x * x + y * y <= 1)
                best = np.where(ok & (tc < best), tc, best)
        return best, None

    def surface(self, p, aux):
        r = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
        side_err = np.abs(r - 1) * min(self.s[0], self.s[1])
        cap_err = np.abs(np.abs(p[:, 2]) - 1) * self.s[2]
        cap = cap_err < side_err
        n = np.stack([np.where(cap, 0, p[:, 0]), np.where(cap, 0, p[:, 1]),
                      np.where(cap, np.sign(p[:, 2]), 0)], 1)
        rm = math.sqrt(self.s[0] * self.s[1])
        u = np.where(cap, p[:, 0] * self.s[0] + 11.3, np.arctan2(p[:, 1], p[:, 0]) * rm)
        v = np.where(cap, p[:, 1] * self.s[1], p[:, 2] * self.s[2])
        return n, [(np.ones(len(p)), u, v)], None


class _Torus(_Prim):
    """Local torus around z: major radius 1, minor radius r (use a uniform scale)."""

    kind = "torus"

    def __init__(self, R, s, c, materials, r=0.3):
        self.r = float(r)
        super().__init__(R, s, c, materials, lo=(-1 - r, -1 - r, -r), hi=(1 + r, 1 + r, r))

    def intersect(self, o, d):
        M = len(d)
        o = np.broadcast_to(o, (M, 3))
        dn_len = np.linalg.norm(d, axis=1)
        dn = d / dn_len[:, None]
        R1 = 1 + self.r
        b = (o * dn).sum(1)
        c = (o * o).sum(1) - R1 * R1
        disc = b * b - c
        cand = np.nonzero(disc > 0)[0]
        t_out = np.full(M, np.inf)
        if len(cand) == 0:
            return t_out, None
        sq = np.sqrt(disc[cand])
        t0 = np.maximum(-b[cand] - sq, 0)
        t1 = -b[cand] + sq
        oc, dc = o[cand], dn[cand]
        t = t0.copy()
        r = self.r
        for _ in range(64):
            p = oc + t[:, None] * dc
            q = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - 1
            sdf = np.sqrt(q * q + p[:, 2] ** 2) - r
            t = t + sdf
        p = oc + t[:, None] * dc
        q = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - 1
        sdf = np.abs(np.sqrt(q * q + p[:, 2] ** 2) - r)
        ok = (sdf < 1e-6) & (t <= t1 + 1e-6) & (t > _EPS_T)
        t_out[cand] = np.where(ok, t / dn_len[cand], np.inf)
        return t_out, None

    def surface(self, p, aux):
        rho = np.maximum(np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2), 1e-12)
        f = 1 - 1 / rho
        n = np.stack([p[:, 0] * f, p[:, 1] * f, p[:, 2]], 1)
        u = np.arctan2(p[:, 1], p[:, 0]) * self.s[0]
        v = np.arctan2(p[:, 2], rho - 1) * self.r * self.s[0]
        return n, [(np.ones(len(p)), u, v)], None


class _HeightField(_Prim):
    """Local z = h(x, y) on |x|, |y| <= 1, 0 <= h <= 1: a sum of sinusoids under a window
    that vanishes on the border (so a patch lying on a plane meets it without a step)."""

    kind = "heightfield"

    def __init__(self, R, s, c, materials, rng, n_waves=5, steps=40):
        super().__init__(R, s, c, materials, lo=(-1, -1, 0), hi=(1, 1, 1))
        k = rng.uniform(1.5, 9.0, n_waves) * np.pi / 2
        ang = rng.uniform(0, 2 * np.pi, n_waves)
        self.kx = k * np.cos(ang)
        self.ky = k * np.sin(ang)
        self.ph = rng.uniform(0, 2 * np.pi, n_waves)
        a = rng.random(n_waves) / k  # smoother for higher frequencies
        self.a = a / a.sum()
        self.steps = steps
        # the surface that is ray cast: h sampled on a grid and interpolated bilinearly (fast,
        # and the same function for every view); normals use the analytic gradient
        n = self.GRID
        g = np.linspace(-1, 1, n)
        gx, gy = np.meshgrid(g, g)
        self.grid = self._h(gx, gy).astype(np.float32)

    GRID = 257

    def _hg(self, x, y, keep32=False):
        """Bilinear interpolation of the height grid at local (x, y)."""
        k = (self.GRID - 1) / 2.0
        X = ((np.asarray(x) + 1) * k).astype(np.float32)
        Y = ((np.asarray(y) + 1) * k).astype(np.float32)
        out = _remap_points(self.grid, X, Y, borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(X.shape)
        return out if keep32 else out.astype(np.float64)

    def _h(self, x, y, grad=False):
        g = np.zeros_like(x)
        gx = np.zeros_like(x) if grad else None
        gy = np.zeros_like(x) if grad else None
        for kx, ky, ph, a in zip(self.kx, self.ky, self.ph, self.a):
            arg = kx * x + ky * y + ph
            g += a * (0.5 + 0.5 * np.sin(arg))
            if grad:
                cs = 0.5 * a * np.cos(arg)
                gx += cs * kx
                gy += cs * ky
        wx = np.clip(1 - x * x, 0, None)
        wy = np.clip(1 - y * y, 0, None)
        w = (wx * wy) ** 2
        h = w * g
        if not grad:
            return h
        dwx = 2 * (wx * wy) * (-2 * x) * wy
        dwy = 2 * (wx * wy) * (-2 * y) * wx
        return h, dwx * g + w * gx, dwy * g + w * gy

    def intersect(self, o, d):
        M = len(d)
        o = np.broadcast_to(o, (M, 3))
        dd = np.where(np.abs(d) < 1e-15, 1e-15, d)
        inv = 1.0 / dd
        ta = (self.lo - o) * inv
        tb = (self.hi - o) * inv
        tmin = np.maximum(np.minimum(ta, tb).max(1), _EPS_T)
        tmax = np.maximum(ta, tb).min(1)
        t_out = np.full(M, np.inf)
        cand = np.nonzero(tmax > tmin)[0]
        if len(cand) == 0:
            return t_out, None
        oc, dc, a, b = o[cand], d[cand], tmin[cand], tmax[cand]
        S = self.steps
        ts = a[:, None] + (b - a)[:, None] * np.linspace(0, 1, S + 1)[None, :]
        ts = ts.astype(np.float32)
        oc32, dc32 = oc.astype(np.float32), dc.astype(np.float32)
        px = oc32[:, 0:1] + ts * dc32[:, 0:1]
        py = oc32[:, 1:2] + ts * dc32[:, 1:2]
        pz = oc32[:, 2:3] + ts * dc32[:, 2:3]
        f = pz - self._hg(px, py, keep32=True)
        sgn = f > 0
        change = sgn[:, 1:] != sgn[:, :-1]
        has = change.any(1)
        idx = np.argmax(change, 1)
        rows = np.nonzero(has)[0]
        if len(rows) == 0:
            return t_out, None
        lo = ts[rows, idx[rows]].astype(np.float64)
        hi = ts[rows, idx[rows] + 1].astype(np.float64)
        flo = f[rows, idx[rows]].astype(np.float64)
        o2, d2 = oc[rows], dc[rows]
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            p = o2 + mid[:, None] * d2
            fm = p[:, 2] - self._hg(p[:, 0], p[:, 1])
            same = (fm > 0) == (flo > 0)
            lo = np.where(same, mid, lo)
            flo = np.where(same, fm, flo)
            hi = np.where(same, hi, mid)
        t_out[cand[rows]] = 0.5 * (lo + hi)
        return t_out, None

    def surface(self, p, aux):
        _, hx, hy = self._h(p[:, 0], p[:, 1], grad=True)
        n = np.stack([-hx, -hy, np.ones(len(p))], 1)
        return n, [(np.ones(len(p)), p[:, 0] * self.s[0], p[:, 1] * self.s[1])], None


def _icosphere(subdiv: int):
    t = (1 + 5 ** 0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    v = [list(_normalize(np.array(x, float))) for x in v]
    for _ in range(subdiv):
        cache = {}
        nf = []

        def mid(i, j):
            key = (min(i, j), max(i, j))
            if key not in cache:
                cache[key] = len(v)
                v.append(list(_normalize(np.array(v[i]) + np.array(v[j]))))
            return cache[key]

        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = nf
    return np.array(v), np.array(f)


class _Mesh(_Prim):
    """A triangle mesh (local vertices in [-1, 1]^3): a displaced icosphere ("rock") or shards."""

    kind = "mesh"

    def __init__(self, R, s, c, materials, verts, faces):
        lo, hi = verts.min(0), verts.max(0)
        super().__init__(R, s, c, materials, lo=lo, hi=hi)
        self.verts = verts
        self.faces = faces
        self.wverts = self.c + verts @ self.A.T
        v0, v1, v2 = (verts[faces[:, i]] for i in range(3))
        self.fnormal = np.cross(v1 - v0, v2 - v0)  # local face normals (gradient form)

    def cast_into(self, bundle, k, zbuf, idbuf, auxbuf):
        """All (pixel, face) pairs whose pixel lies in the face's projected bounding rectangle are
        tested at once (Moller-Trumbore); the nearest hit per pixel wins."""
        reg = bundle.region(self.corners())
        if reg is None:
            return
        u, v, ok = bundle.project(self.wverts)
        F = self.faces
        if ok.all():
            fu, fv = u[F], v[F]
            x0 = np.maximum(np.ceil(fu.min(1) - 0.5), reg[2]).astype(np.int64)
            x1 = np.minimum(np.floor(fu.max(1) - 0.5) + 1, reg[3]).astype(np.int64)
            y0 = np.maximum(np.ceil(fv.min(1) - 0.5), reg[0]).astype(np.int64)
            y1 = np.minimum(np.floor(fv.max(1) - 0.5) + 1, reg[1]).astype(np.int64)
        else:  # a vertex behind the camera: every face over the whole region
            n = len(F)
            y0, y1 = np.full(n, reg[0]), np.full(n, reg[1])
            x0, x1 = np.full(n, reg[2]), np.full(n, reg[3])
        w = np.maximum(x1 - x0, 0)
        h = np.maximum(y1 - y0, 0)
        area = w * h
        faces = np.nonzero(area > 0)[0]
        if len(faces) == 0:
            return
        area = area[faces]
        fid = np.repeat(faces, area)
        starts = np.repeat(np.cumsum(area) - area, area)
        kk = np.arange(len(fid)) - starts
        wf = w[fid]
        pix = (y0[fid] + kk // wf) * bundle.W + (x0[fid] + kk % wf)
        Wv = self.wverts
        a = Wv[F[fid, 0]]
        e1 = Wv[F[fid, 1]] - a
        e2 = Wv[F[fid, 2]] - a
        d = bundle.d.reshape(-1, 3)[pix]
        o = bundle.o if bundle.o.shape[0] == 1 else bundle.o.reshape(-1, 3)[pix]

        def cross(x, y):
            return np.stack([x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1],
                             x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2],
                             x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]], 1)

        pvec = cross(d, e2)
        det = (pvec * e1).sum(1)
        tvec = o - a
        qvec = cross(tvec, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            uu = (tvec * pvec).sum(1) * inv
            vv = (d * qvec).sum(1) * inv
            t = (qvec * e2).sum(1) * inv
        hit = (np.abs(det) > 1e-18) & (uu >= -1e-9) & (vv >= -1e-9) & (uu + vv <= 1 + 1e-9) & (t > _EPS_T)
        hit &= t < zbuf.ravel()[pix]
        if not hit.any():
            return
        pix, t, fid = pix[hit], t[hit], fid[hit]
        order = np.lexsort((t, pix))
        pix, t, fid = pix[order], t[order], fid[order]
        first = np.concatenate([[True], pix[1:] != pix[:-1]])
        pix, t, fid = pix[first], t[first], fid[first]
        zbuf.ravel()[pix] = t
        idbuf.ravel()[pix] = k
        auxbuf.ravel()[pix] = fid

    def surface(self, p, aux):
        n = self.fnormal[aux]
        return n, self._triplanar(p, n), None


def _rock(rng, subdiv=1):
    v, f = _icosphere(subdiv)
    # smooth random radial displacement: low-order random field on the sphere
    disp = np.ones(len(v))
    for _ in range(4):
        k = rng.normal(size=3)
        disp += rng.uniform(0.05, 0.25) * np.sin(v @ k * rng.uniform(1, 3) + rng.uniform(0, 6.3))
    v = v * np.clip(disp, 0.4, None)[:, None]
    v = v / np.abs(v).max()
    return v, f


def _shards(rng, n=6):
    v = rng.uniform(-1, 1, (3 * n, 3))
    # make the triangles reasonably large and not degenerate
    f = np.arange(3 * n).reshape(n, 3)
    return v, f


# ----------------------------------------------------------------------------------------------
# Scene description and rendering
# ----------------------------------------------------------------------------------------------


@dataclass
class _World:
    prims: list
    textures: list            # list of mip pyramids
    ambient: np.ndarray       # [3]
    dir_lights: list          # [(direction towards light [3], colour*intensity [3], casts shadow)]
    point_lights: list        # [(position [3], colour*intensity [3], falloff radius)]
    shadow: Optional[dict] = None


def _cast(bundle, prims):
    H, W = bundle.H, bundle.W
    zbuf = np.full((H, W), np.inf)
    idbuf = np.full((H, W), -1, np.int32)
    auxbuf = np.zeros((H, W), np.int32)
    for k, p in enumerate(prims):
        p.cast_into(bundle, k, zbuf, idbuf, auxbuf)
    return zbuf, idbuf, auxbuf


def _build_shadow_map(world: _World, res: int):
    casters = [p for p in world.prims if not p.background]
    key = [l for l in world.dir_lights if l[2]]
    if not casters or not key:
        return None
    spheres = [p.bounding_sphere() for p in casters]
    ctr = np.mean([s[0] for s in spheres], 0)
    rad = max(np.linalg.norm(s[0] - ctr) + s[1] for s in spheres)
    rad = min(rad, 6.0)
    rays = _OrthoRays(-key[0][0], ctr, rad, res)
    z, _, _ = _cast(rays, casters)
    return {"rays": rays, "z": z}


def _shadow_factor(sm: dict, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """1 = lit, 0 = shadowed, with 2x2 percentage-closer filtering."""
    rays = sm["rays"]
    z = sm["z"]
    q = p + n * (1.5 * rays.texel)
    u, v, _ = rays.project(q)
    depth = (q - rays.origin) @ rays.L
    x = u - 0.5
    y = v - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = x - x0
    fy = y - y0
    R = rays.H
    lit = np.zeros(len(p))
    bias = 1.0 * rays.texel
    for dy in (0, 1):
        for dx in (0, 1):
            xi = x0 + dx
            yi = y0 + dy
            inside = (xi >= 0) & (xi < R) & (yi >= 0) & (yi < R)
            zz = np.full(len(p), np.inf)
            zz[inside] = z[yi[inside], xi[inside]]
            w = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
            lit += w * (depth <= zz + bias)
    return lit


def _shade(world: _World, parts: list) -> list:
    """Linear radiance [H, W, 3] float32 of each (perspective rays, zbuf, ids, aux) in `parts`.

    All views are shaded together (the per-object work is then paid once). Per object: surface
    normal (facing the viewer) and mip-mapped albedo; then the lighting of all pixels at once
    (functions of the 3D point and normal only, except the specular term).
    """
    sizes = [b.H * b.W for b, _, _, _ in parts]
    N = sum(sizes)
    ids = np.concatenate([i.ravel() for _, _, i, _ in parts])
    order = np.argsort(ids.astype(np.int16), kind="stable")  # radix sort
    counts = np.bincount(ids + 1, minlength=len(world.prims) + 1)
    starts = np.concatenate([[0], np.cumsum(counts)])
    t_all = np.concatenate([z.ravel() for _, z, _, _ in parts])
    aflat = np.concatenate([a.ravel() for _, _, _, a in parts])
    dnorm = np.concatenate([b.dnorm.ravel() for b, _, _, _ in parts])
    inv_f = np.concatenate([np.full(n, 1.0 / b.pix_per_z) for (b, _, _, _), n in zip(parts, sizes)])
    hit = ids >= 0
    t_all = np.where(hit, t_all, 0.0)
    d_all = np.concatenate([b.d.reshape(-1, 3) for b, _, _, _ in parts])
    o_all = np.concatenate([np.broadcast_to(b.o.reshape(-1, 3)[:1], (n, 3)) for (b, _, _, _), n in zip(parts, sizes)])
    p_all = o_all + t_all[:, None] * d_all
    dh_all = (d_all / dnorm[:, None]).astype(np.float32)
    n_all = np.zeros((N, 3), np.float32)
    alb_all = np.zeros((N, 3), np.float32)
    spec_s = np.zeros(N, np.float32)
    spec_e = np.ones(N, np.float32)
    emis = np.zeros(N, bool)
    for k, prim in enumerate(world.prims):
        idx = order[starts[k + 1]:starts[k + 2]]
        if len(idx) == 0:
            continue
        t = t_all[idx]
        p = p_all[idx]
        pl = (p - prim.c) @ prim.Ainv.T
        nl, uvsets, mat_idx = prim.surface(pl, aflat[idx])
        n = _normalize(nl @ prim.Ainv)
        cosv = (n * dh_all[idx]).sum(1)
        n *= -np.sign(cosv + 1e-30)[:, None]  # face the viewer
        n_all[idx] = n
        # texel footprint: the geometric mean of the along- and across-slope footprints
        foot = t * inv_f[idx] * dnorm[idx] / np.sqrt(np.maximum(np.abs(cosv), 0.02))
        mats = prim.materials
        groups = [(0, None)] if mat_idx is None else [(int(mi), np.nonzero(mat_idx == mi)[0])
                                                      for mi in np.unique(mat_idx)]
        nset = len(uvsets)
        for mi, sel in groups:
            m = mats[mi]
            if sel is None:
                w = [uv[0] for uv in uvsets]
                us = [uv[1] for uv in uvsets]
                vs = [uv[2] for uv in uvsets]
                f, gidx = foot, idx
            else:
                w = [uv[0][sel] for uv in uvsets]
                us = [uv[1][sel] for uv in uvsets]
                vs = [uv[2][sel] for uv in uvsets]
                f, gidx = foot[sel], idx[sel]
            uu = np.concatenate(us) if nset > 1 else us[0]
            vv = np.concatenate(vs) if nset > 1 else vs[0]
            x = (m.rot[0, 0] * uu + m.rot[0, 1] * vv) * m.scale + m.offset[0]
            y = (m.rot[1, 0] * uu + m.rot[1, 1] * vv) * m.scale + m.offset[1]
            lod = np.log2(np.maximum(f * m.scale, 1e-6))
            if nset > 1:
                lod = np.tile(lod, nset)
            samp = _sample_mip(world.textures[m.tex], x, y, lod)
            if nset > 1:
                samp = samp.reshape(nset, -1, 3)
                alb = (np.stack(w)[..., None].astype(np.float32) * samp).sum(0)
            else:
                alb = samp
            alb = alb * m.tint
            if m.emissive:  # sky: brighter towards the horizon
                q = _normalize(p_all[gidx] - prim.c)
                alb = alb * (1.25 - 0.45 * np.clip(q[:, 2], 0, 1))[:, None].astype(np.float32)
                emis[gidx] = True
            alb_all[gidx] = alb
            if m.spec > 0:
                spec_s[gidx] = m.spec
                spec_e[gidx] = m.shin
    lit = hit & ~emis
    li = np.nonzero(lit)[0]
    n, p, dh = n_all[li], p_all[li].astype(np.float32), dh_all[li]
    light = world.ambient[None, :].astype(np.float32) * (0.75 + 0.25 * n[:, 2:3])
    has_spec = spec_s[li] > 0
    spec = np.zeros((len(li), 3), np.float32)
    for ldir, lcol, shadowed in world.dir_lights:
        ldir, lcol = ldir.astype(np.float32), lcol.astype(np.float32)
        c = np.clip(n @ ldir, 0, None)
        if shadowed and world.shadow is not None:
            c = c * _shadow_factor(world.shadow, p, n)
        light = light + c[:, None] * lcol[None, :]
        if has_spec.any():
            sp = np.nonzero(has_spec)[0]
            h = _normalize(ldir[None, :] - dh[sp])
            e = np.clip((n[sp] * h).sum(1), 0, None) ** spec_e[li[sp]]
            spec[sp] += (e * (c[sp] > 0) * np.minimum(c[sp] * 4, 1))[:, None] * lcol
    for lpos, lcol, lr in world.point_lights:
        lpos, lcol = lpos.astype(np.float32), lcol.astype(np.float32)
        dv = lpos[None, :] - p
        dist2 = (dv * dv).sum(1)
        c = np.clip((n * dv).sum(1), 0, None) / np.sqrt(dist2) / (1 + dist2 / (lr * lr))
        light = light + c[:, None] * lcol[None, :]
    out = alb_all
    out[li] = alb_all[li] * light + spec_s[li, None] * spec
    out[~hit] = 0
    res, a = [], 0
    for (b, _, _, _), n in zip(parts, sizes):
        res.append(out[a:a + n].reshape(b.H, b.W, 3))
        a += n
    return res


class _ViewCast:
    """One view's rays and ray-cast buffers (one ray through each pixel centre)."""

    def __init__(self, world: _World, K, T, width, height):
        self.K, self.T, self.width, self.height = K, T, width, height
        self.rays = _PerspectiveRays(K, T, width, height)
        self.zbuf, self.ids, self.aux = _cast(self.rays, world.prims)
        self.depth = np.where(np.isfinite(self.zbuf), self.zbuf, 0.0)
        sky_ids = [k for k, p in enumerate(world.prims) if p.kind == "sky"]
        self.sky = np.isin(self.ids, sky_ids) if sky_ids else np.zeros(self.ids.shape, bool)



def _radiance(world: _World, casts: list, supersample: int = 1) -> list:
    """Linear radiance [H, W, 3] of each _ViewCast; supersample > 1 averages ss x ss rays per
    pixel (sub-pixel rays cast anew, shaded one view at a time to bound memory)."""
    if supersample <= 1:
        return _shade(world, [(c.rays, c.zbuf, c.ids, c.aux) for c in casts])
    ss = int(supersample)
    out = []
    for c in casts:
        Kss = np.diag([ss, ss, 1.0]) @ c.K  # exact under the pixel-centre convention
        sub = _ViewCast(world, Kss, c.T, c.width * ss, c.height * ss)
        rad = _shade(world, [(sub.rays, sub.zbuf, sub.ids, sub.aux)])[0]
        out.append(rad.reshape(c.height, ss, c.width, ss, 3).mean((1, 3)))
    return out


def _render(world: _World, K, T, width, height, supersample: int = 1):
    """(linear radiance [H, W, 3], depth [H, W] (0 = nothing hit), sky mask [H, W])."""
    vc = _ViewCast(world, K, T, width, height)
    return _radiance(world, [vc], supersample)[0], vc.depth, vc.sky


# ----------------------------------------------------------------------------------------------
# Scene layout
# ----------------------------------------------------------------------------------------------


def _log_uniform(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


class _MatFactory:
    def __init__(self, rng, tex_size):
        self.rng = rng
        self.tex_size = tex_size
        self.kinds: list = []

    def __call__(self, patch=(0.3, 2.5), kind=None, emissive=False, spec_prob=0.15):
        rng = self.rng
        if kind is None:
            kind = _TEX_KINDS[rng.choice(len(_TEX_KINDS), p=_TEX_PROBS / _TEX_PROBS.sum())]
        self.kinds.append(kind)
        a = rng.uniform(0, 2 * math.pi)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        if rng.random() < 0.15:  # anisotropic stretch
            rot = rot @ np.diag([1.0, rng.uniform(0.3, 1.0)])
        scale = self.tex_size / _log_uniform(rng, *patch)
        spec = rng.uniform(0.05, 0.35) if rng.random() < spec_prob else 0.0
        return _Material(tex=len(self.kinds) - 1, scale=scale, rot=rot,
                         offset=rng.uniform(0, 4 * self.tex_size, 2),
                         tint=np.ones(3, np.float32), spec=spec, shin=float(rng.uniform(8, 80)),
                         emissive=emissive)


def _make_object(rng, kind, center, size, mat, upright=False, ground_z=None):
    """One primitive of `kind` with characteristic size `size` at `center`."""
    R = _rot_z(rng.uniform(0, 2 * math.pi)) if upright else _random_rotation(rng)
    c = np.array(center, float)
    if kind == "box":
        s = size * rng.uniform(0.3, 1.0, 3)
        if upright and ground_z is not None:
            c[2] = ground_z + s[2]
        return _Box(R, s, c, mat)
    if kind == "sphere":
        s = size * (np.ones(3) * rng.uniform(0.5, 1.0) if rng.random() < 0.5 else rng.uniform(0.3, 1.0, 3))
        if upright and ground_z is not None:
            c[2] = ground_z + s[2] * 0.9
        return _Sphere(R, s, c, mat)
    if kind == "cylinder":
        r = size * rng.uniform(0.15, 0.7)
        s = np.array([r, r * rng.uniform(0.7, 1.0), size * rng.uniform(0.3, 1.2)])
        if upright and ground_z is not None:
            c[2] = ground_z + s[2]
        return _Cylinder(R, s, c, mat)
    if kind == "torus":
        sc = size * rng.uniform(0.5, 1.0)
        return _Torus(R, np.full(3, sc), c, mat, r=rng.uniform(0.12, 0.5))
    if kind in ("rect", "disc"):
        s = np.array([size * rng.uniform(0.5, 1.8), size * rng.uniform(0.5, 1.8), 1.0])
        return _Rect(R, s, c, mat, shape=kind)
    if kind == "slab":  # thin box: boards, shelves
        s = np.array([size * rng.uniform(0.5, 1.5), size * rng.uniform(0.3, 1.0), size * rng.uniform(0.01, 0.06)])
        return _Box(R, s, c, mat)
    if kind == "rod":
        r = size * _log_uniform(rng, 0.01, 0.08)
        L = size * rng.uniform(1.5, 4.0)
        if upright:
            R = _frame_from_z(np.array([0, 0, 1.0]) + rng.normal(0, 0.15, 3), rng)
        return _Cylinder(R, np.array([r, r, L]), c, mat)
    if kind == "fence":
        per = size * _log_uniform(rng, 0.06, 0.3)
        bx = per * rng.uniform(0.08, 0.5)
        by = per * rng.uniform(0.08, 0.5) if rng.random() < 0.5 else (-1.0 if rng.random() < 0.5 else per * 0.1)
        s = np.array([size * rng.uniform(0.8, 2.0), size * rng.uniform(0.6, 1.5), 1.0])
        if upright:
            R = _rot_z(rng.uniform(0, 2 * math.pi)) @ _rot_axis([1.0, 0, 0], math.pi / 2 + rng.normal(0, 0.1))
            if ground_z is not None:
                c[2] = ground_z + s[1]
        lat = (per, bx, by, rng.uniform(0, per), rng.uniform(0, per))
        return _Rect(R, s, c, mat, lattice=lat)
    if kind == "heightfield":
        s = np.array([size * rng.uniform(0.8, 1.6), size * rng.uniform(0.8, 1.6), size * rng.uniform(0.2, 0.8)])
        if ground_z is not None and upright:
            c[2] = ground_z
        return _HeightField(R, s, c, mat, rng)
    if kind == "mesh":
        if rng.random() < 0.75:
            v, f = _rock(rng, subdiv=int(rng.integers(1, 3)))
        else:
            v, f = _shards(rng, int(rng.integers(3, 9)))
        s = size * rng.uniform(0.4, 1.0, 3)
        if upright and ground_z is not None:
            c[2] = ground_z + s[2] * 0.8
        return _Mesh(R, s, c, mat, v, f)
    raise ValueError(kind)


def _make_object_named(rng, kind, *args, **kwargs):
    p = _make_object(rng, kind, *args, **kwargs)
    p.kind = kind if kind not in ("box", "sphere") else p.kind
    return p


_OBJ_KINDS = ("box", "sphere", "cylinder", "torus", "rect", "disc", "slab", "rod", "fence",
              "heightfield", "mesh")
_OBJ_PROBS = np.array([0.17, 0.14, 0.11, 0.06, 0.1, 0.04, 0.06, 0.14, 0.05, 0.05, 0.08])


def _sample_ref_camera(rng, width, height, focal_range):
    target = rng.normal(0, 0.15, 3)
    dist = rng.uniform(2.0, 4.5)
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(rng.uniform(-5, 55))
    C = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    C[2] = max(C[2], -0.85)
    u = rng.random()
    roll = rng.normal(0, math.radians(4)) if u < 0.82 else (
        rng.uniform(-math.radians(30), math.radians(30)) if u < 0.97 else rng.uniform(-math.pi, math.pi))
    f = rng.uniform(*focal_range) * width
    return C, target, roll, f


def _intrinsics(rng, f, width, height):
    K = np.array([[f, 0, width / 2 + rng.normal(0, 0.01 * width)],
                  [0, f, height / 2 + rng.normal(0, 0.01 * height)],
                  [0, 0, 1.0]])
    return K


def _sample_source(rng, ref, mode, width, height, baseline_range, shrink=1.0):
    C0, target, roll0, f0, T0 = ref
    dist = np.linalg.norm(C0 - target)
    b = dist * _log_uniform(rng, baseline_range[0], max(baseline_range[1] * shrink, baseline_range[0] * 1.01))
    f = float(np.clip(f0 * math.exp(rng.normal(0, 0.12)), 0.5 * width, 2.0 * width))
    K = _intrinsics(rng, f, width, height)
    if mode == "parallel":
        R0 = T0[:3, :3]
        psi = rng.uniform(0, 2 * math.pi)
        off_c = b * np.array([math.cos(psi), 0.35 * math.sin(psi), rng.normal(0, 0.15)])
        C = C0 + R0.T @ off_c
        Rn = _rot_axis(rng.normal(size=3), math.radians(rng.uniform(0, 2.5)))
        R = R0 @ Rn
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ C
    else:
        fwd = _normalize(target - C0)
        h = _normalize(np.cross(fwd, [0, 0, 1.0])) if abs(fwd[2]) < 0.99 else np.array([1.0, 0, 0])
        vt = np.cross(h, fwd)
        psi = rng.uniform(0, 2 * math.pi)
        off = b * (math.cos(psi) * h + 0.5 * math.sin(psi) * vt)
        tgt = target + rng.normal(0, 0.04 * dist, 3)
        dk = dist * math.exp(rng.normal(0, 0.12))
        C = tgt + _normalize(C0 + off - tgt) * dk
        roll = roll0 + rng.normal(0, math.radians(3)) if rng.random() < 0.9 else rng.uniform(-math.pi, math.pi) * 0.25
        T = look_at(C, tgt, roll=roll)
    C[2] = max(C[2], -0.9)
    T[:3, 3] = -T[:3, :3] @ C
    return K, T


def _overlap(depth_ref, K_ref, T_ref, depth_src, K_src, T_src, stride=2, tol=0.01):
    """Share of reference pixels (on a grid) visible in the source with consistent depth."""
    H, W = depth_ref.shape
    ys, xs = np.mgrid[0:H:stride, 0:W:stride]
    z = depth_ref[ys, xs].ravel()
    good = z > 0
    if not good.any():
        return 0.0
    pix = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5, np.ones(xs.size)], 0)
    pc = (_inv_K(K_ref) @ pix) * z
    T = T_src @ _inv_T(T_ref)
    q = T[:3, :3] @ pc + T[:3, 3:4]
    zs = q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (K_src @ q)[:2] / zs
    Hs, Ws = depth_src.shape
    ok = good & (zs > 0) & (uv[0] >= 0) & (uv[0] < Ws) & (uv[1] >= 0) & (uv[1] < Hs)
    ui = np.clip(np.floor(np.nan_to_num(uv[0])).astype(int), 0, Ws - 1)
    vi = np.clip(np.floor(np.nan_to_num(uv[1])).astype(int), 0, Hs - 1)
    ds = depth_src[vi, ui]
    vis = ok & (np.abs(zs - ds) <= tol * np.maximum(ds, 1e-12))
    return float(vis.sum() / good.sum())


def _camera_clear(C, prims, margin):
    for p in prims:
        if isinstance(p, _Box) and p.inside:
            q = p.Ainv @ (C - p.c)
            if np.abs(q).max() > 1 - 1e-3 or np.min((1 - np.abs(q)) * p.s) < margin:
                return False
        elif isinstance(p, _Sphere) and p.inside:
            continue
        elif p.infinite:
            q = p.Ainv @ (C - p.c)
            if q[2] * p.s[2] < margin:
                return False
        elif p.distance_to(C) < margin:
            return False
    return True


def _photometric(rng, rad: np.ndarray, gain: float, *, noise=True, blur=True, jpeg=True) -> np.ndarray:
    """Linear radiance -> uint8 sRGB-ish image with this view's camera effects."""
    img = rad * gain * math.exp(rng.normal(0, 0.2))                  # exposure
    img = img * np.exp(rng.normal(0, 0.06, 3)).astype(np.float32)    # white balance
    H, W = img.shape[:2]
    if rng.random() < 0.3:                                           # vignetting
        yy, xx = np.mgrid[0:H, 0:W]
        r2 = ((xx + 0.5 - W / 2) ** 2 + (yy + 0.5 - H / 2) ** 2) / (0.25 * (W * W + H * H))
        img = img * (1 - rng.uniform(0.1, 0.4) * r2)[..., None].astype(np.float32)
    if blur and rng.random() < 0.5:
        sig = rng.uniform(0.3, 1.0) * float(np.clip(max(W, H) / 480, 0.5, 2.0))
        if rng.random() < 0.2:                                       # motion blur
            L = max(2, int(round(sig * 3)))
            k = np.zeros((L, L), np.float32)
            a = rng.uniform(0, math.pi)
            cv2.line(k, (int(L / 2 - math.cos(a) * L / 2), int(L / 2 - math.sin(a) * L / 2)),
                     (int(L / 2 + math.cos(a) * L / 2), int(L / 2 + math.sin(a) * L / 2)), 1.0, 1)
            k /= max(k.sum(), 1e-6)
            img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
        else:
            img = cv2.GaussianBlur(img, (0, 0), sig, borderType=cv2.BORDER_REFLECT)
    img = np.clip(img, 0, None)
    if noise:
        read = rng.uniform(0.0, 0.012)
        shot = rng.uniform(0.0, 0.006)
        sd = np.sqrt(read * read + shot * img)
        img = img + sd * rng.standard_normal(img.shape, dtype=np.float32)
    img = np.clip(img, 0, 1) ** (1 / 2.2)
    out = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    if jpeg and rng.random() < 0.4:
        q = int(rng.integers(35, 96))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def make_scene(seed: int, num_views: int = 5, width: int = 160, height: int = 128, *,
               depth_range: tuple = (0.3, 500.0), focal_range: tuple = (0.6, 1.6),
               baseline_range: tuple = (0.02, 0.6), min_overlap: float = 0.4,
               num_objects: Optional[tuple] = None, tex_size: Optional[int] = None,
               photometric: bool = True, shadows: Optional[bool] = None,
               background: Optional[str] = None, supersample: int = 1,
               texture_override: Optional[Callable[[str, np.ndarray], np.ndarray]] = None) -> SynthScene:
    """Render one seeded multi-view scene. View 0 is the reference; views 1.. are its sources.

    depth_range: the reference view's depths (all but the sky dome's) lie in this interval
      (metres) after the random log-uniform global scaling (when the scene's own depth ratio
      allows it; otherwise the scale centres the ratio on the interval).
    focal_range: focal length of the reference as a multiple of the width (sources vary by ~12 %).
    baseline_range: source baselines as a share of the reference's distance to its look-at point
      (log-uniform; 0.02 ~ 1 degree of parallax, 0.6 ~ 34 degrees).
    min_overlap: a source that sees less than this share of the reference is re-drawn (with a
      shorter baseline) up to 6 times.
    num_objects: (lo, hi) count of foreground objects (default (6, 20)).
    tex_size: texture resolution (default: from the image size, 128..512).
    photometric: False gives noise-free, blur-free, JPEG-free images with equal exposure.
    shadows: force the key light's shadow map on or off (default: random, 70 % on).
    background: "room" or "outdoor" (default: random).
    supersample: anti-aliasing of the images: ss x ss rays per pixel, averaged (the depth is
      still the exact depth of the ray through the pixel centre). Costs ~ss^2 in shading; use
      2 or 3 for showcase scenes, 1 (default) for bulk training data.
    texture_override: for diagnosis, texture_override(kind, texture) replaces each material's texture (of one of
      _TEX_KINDS, or "sky") after its colour jitter: marker renders that show which pixels see which kind of
      surface. Every random stream runs as without it, so the geometry, cameras, lights and noise are the same.
    """
    seed = int(seed)
    rng = np.random.default_rng([seed, 0])
    rng_tex = np.random.default_rng([seed, 1])
    rng_cam = np.random.default_rng([seed, 2])
    if tex_size is None:
        tex_size = int(np.clip(2 ** round(math.log2(max(width, height) * 0.8)), 128, 512))
    mats = _MatFactory(rng, tex_size)

    # ---- cameras (canonical units; scene around the origin, world z up, ground at z = -1)
    C0, target, roll0, f0 = _sample_ref_camera(rng_cam, width, height, focal_range)
    T0 = look_at(C0, target, roll=roll0)
    K0 = _intrinsics(rng_cam, f0, width, height)
    rig = "parallel" if rng_cam.random() < 0.25 else "converge"
    ref = (C0, target, roll0, f0, T0)
    view_rngs = [np.random.default_rng([seed, 100 + k]) for k in range(num_views)]
    cams = [(K0, T0)] + [_sample_source(view_rngs[k], ref, rig, width, height, baseline_range)
                         for k in range(1, num_views)]
    centers = [(-T[:3, :3].T @ T[:3, 3]) for _, T in cams]
    dist = float(np.linalg.norm(C0 - target))
    ground_z = -1.0

    # ---- objects
    lo_n, hi_n = num_objects or (6, 20)
    n_obj = int(rng.integers(lo_n, hi_n + 1))
    prims: list = []
    kinds = rng.choice(len(_OBJ_KINDS), size=n_obj, p=_OBJ_PROBS / _OBJ_PROBS.sum())
    spread = rng.uniform(0.6, 1.4)
    for ki in kinds:
        kind = _OBJ_KINDS[ki]
        ang = rng.uniform(0, 2 * math.pi)
        rr = spread * math.sqrt(rng.random())
        ctr = np.array([rr * math.cos(ang), rr * math.sin(ang), rng.uniform(-0.9, 0.6)])
        size = _log_uniform(rng, 0.12, 0.6)
        upright = rng.random() < 0.5
        prims.append(_make_object_named(rng, kind, ctr, size, mats(), upright=upright, ground_z=ground_z))
    if rng.random() < 0.4:  # a big slanted plane behind or through the cluster
        back = target + _normalize(target - C0) * rng.uniform(0.5, 1.5)
        R = _frame_from_z(_normalize(C0 - back) + rng.normal(0, 0.4, 3), rng)
        s = np.array([rng.uniform(1.0, 2.5), rng.uniform(1.0, 2.5), 1.0])
        prims.append(_Rect(R, s, back, mats(patch=(0.5, 3.0))))
    # occluders between a camera and the look-at point
    for _ in range(int(rng.integers(0, 6))):
        ci = 0 if rng.random() < 0.6 else int(rng.integers(len(centers)))
        a = rng.uniform(0.3, 0.75)
        ctr = centers[ci] + (target - centers[ci]) * a + rng.normal(0, 0.25 * dist * (1 - a), 3)
        kind = rng.choice(["rod", "rod", "rod", "fence", "sphere", "box", "slab"])
        size = _log_uniform(rng, 0.06, 0.3) * (dist * (1 - a) / 1.5)
        prims.append(_make_object_named(rng, str(kind), ctr, size, mats(), upright=rng.random() < 0.5))
    margin = 0.08 * dist
    prims = [p for p in prims if all(p.distance_to(C) > margin for C in centers)]

    # ---- background
    bg = background or ("room" if rng.random() < 0.55 else "outdoor")
    obj_lo = np.array([-1.5, -1.5, ground_z])
    obj_hi = np.array([1.5, 1.5, 1.0])
    pts = np.vstack(centers + [obj_lo, obj_hi])
    if bg == "room":
        m = np.array([_log_uniform(rng, 0.3, 8.0) for _ in range(6)])
        if rng.random() < 0.15:
            m *= rng.uniform(2, 5)  # a hall
        lo = pts.min(0) - m[:3]
        hi = pts.max(0) + m[3:]
        lo[2] = ground_z
        hi[2] = max(hi[2], pts[:, 2].max() + 0.3)
        room_mats = [mats(patch=(0.5, 4.0)), mats(patch=(0.5, 4.0)), mats(patch=(0.5, 4.0))]
        prims.append(_Box(_rot_z(0.0), (hi - lo) / 2, (hi + lo) / 2, room_mats, inside=True))
    else:
        if rng.random() < 0.4:  # rolling terrain patch on the ground
            sz = rng.uniform(3, 8)
            hf = _HeightField(_rot_z(rng.uniform(0, 6.3)), np.array([sz, sz, rng.uniform(0.2, 1.2)]),
                              np.array([rng.normal(0, 1), rng.normal(0, 1), ground_z]),
                              mats(patch=(0.5, 3.0)), rng)
            prims.append(hf)
        prims.append(_Rect(np.eye(3), np.ones(3), np.array([0, 0, ground_z]), mats(patch=(0.5, 4.0)),
                           infinite=True))
        for _ in range(int(rng.integers(0, 6))):  # distant buildings, hills
            ang = rng.uniform(0, 2 * math.pi)
            rr = rng.uniform(6, 25)
            s = np.array([rng.uniform(0.5, 4), rng.uniform(0.5, 4), rng.uniform(1, 8)])
            c = np.array([rr * math.cos(ang), rr * math.sin(ang), ground_z + s[2]])
            prims.append(_Box(_rot_z(rng.uniform(0, 6.3)), s, c, mats(patch=(1.0, 8.0))))
        rs = rng.uniform(30, 200)
        # sky coordinates are (direction / (0.3 + |up|)) * radius: the texture spans the sky ~1-3x
        sky = mats(patch=(1.0 * rs, 4.0 * rs), kind="sky" if rng.random() < 0.85 else "photo", emissive=True)
        prims.append(_Sphere(np.eye(3), np.full(3, rs), np.zeros(3), sky, inside=True))
    prims = [p for p in prims if p.background or all(p.distance_to(C) > margin for C in centers)]

    # ---- textures (colour-jittered), sky made bright and bluish
    textures = []
    for i, kind in enumerate(mats.kinds):
        tex = _make_texture(rng_tex, tex_size, kind)
        if kind != "sky":
            tex = _color_jitter(rng_tex, tex)
        if texture_override is not None:
            tex = np.asarray(texture_override(kind, tex), np.float32)
        textures.append(_mipmaps(tex))
    for p in prims:
        for m in p.materials:
            if m.emissive:
                m.tint = np.full(3, rng.uniform(0.7, 1.5), np.float32)

    # ---- lights
    def dir_from(el_deg, az):
        el = math.radians(el_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])

    warm = np.array([1.0, 0.95, 0.85]) * np.exp(rng.normal(0, 0.08, 3))
    dir_lights = [(dir_from(rng.uniform(20, 80), rng.uniform(0, 6.3)), warm * rng.uniform(0.8, 1.4), True)]
    for _ in range(int(rng.integers(0, 3))):
        dir_lights.append((dir_from(rng.uniform(-20, 70), rng.uniform(0, 6.3)),
                           np.exp(rng.normal(0, 0.15, 3)) * rng.uniform(0.1, 0.45), False))
    point_lights = []
    if rng.random() < 0.3:
        pos = np.array([rng.normal(0, 1.5), rng.normal(0, 1.5), rng.uniform(0.5, 2.5)])
        point_lights.append((pos, np.exp(rng.normal(0, 0.15, 3)) * rng.uniform(0.3, 1.2), rng.uniform(0.5, 2.0)))
    ambient = np.array([0.8, 0.9, 1.0]) * np.exp(rng.normal(0, 0.05, 3)) * rng.uniform(0.08, 0.45)
    world = _World(prims, textures, ambient, dir_lights, point_lights)
    use_shadows = (rng.random() < 0.7) if shadows is None else shadows
    if use_shadows:
        world.shadow = _build_shadow_map(world, res=int(np.clip(max(width, height), 160, 640)))

    # ---- render; re-draw sources that do not overlap the reference enough
    casts, depths, skies = [], [], []
    for k, (K, T) in enumerate(cams):
        vc = _ViewCast(world, K, T, width, height)
        if k > 0:
            ov = _overlap(depths[0], cams[0][0], cams[0][1], vc.depth, K, T)
            best = (ov, vc)
            shrink = 1.0
            tries = 0
            while best[0] < min_overlap and tries < 6:
                tries += 1
                shrink *= 0.6
                K2, T2 = _sample_source(view_rngs[k], ref, rig, width, height, baseline_range, shrink)
                C2 = -T2[:3, :3].T @ T2[:3, 3]
                if not _camera_clear(C2, prims, margin):
                    continue
                vc2 = _ViewCast(world, K2, T2, width, height)
                ov2 = _overlap(depths[0], cams[0][0], cams[0][1], vc2.depth, K2, T2)
                if ov2 > best[0]:
                    best = (ov2, vc2)
            vc = best[1]
            cams[k] = (vc.K, vc.T)
        casts.append(vc)
        depths.append(vc.depth)
        skies.append(vc.sky)
    rads = _radiance(world, casts, supersample)
    del casts
    overlap = np.array([1.0] + [_overlap(depths[0], cams[0][0], cams[0][1], depths[k], *cams[k])
                                for k in range(1, num_views)])

    # ---- global scale: reference depths (but the sky's) inside depth_range
    zr = depths[0][(depths[0] > 0) & ~skies[0]]
    if zr.size == 0:
        zr = depths[0][depths[0] > 0]
    dmin, dmax = float(zr.min()), float(zr.max())
    lo_s, hi_s = depth_range[0] / dmin, depth_range[1] / dmax
    scale = _log_uniform(rng, lo_s, hi_s) if lo_s < hi_s else math.sqrt(lo_s * hi_s)

    # ---- photometric pipeline
    ref_lum = rads[0].mean(-1)
    gain = 0.85 / max(float(np.percentile(ref_lum, 97)), 1e-6)
    views = []
    for k in range(num_views):
        K, T = cams[k]
        T = T.copy()
        T[:3, 3] *= scale
        prng = np.random.default_rng([seed, 200 + k])
        if photometric:
            img = _photometric(prng, rads[k], gain)
        else:
            img = np.clip(np.clip(rads[k] * gain, 0, 1) ** (1 / 2.2) * 255 + 0.5, 0, 255).astype(np.uint8)
        views.append(SynthView(name=f"view_{k:03d}.png", image=img,
                               depth=(depths[k] * scale).astype(np.float32), K=K.astype(np.float64),
                               cam_from_world=T, sky=skies[k]))
    info = {"background": bg, "rig": rig, "objects": [p.kind for p in prims],
            "textures": list(mats.kinds), "shadows": bool(world.shadow is not None),
            "split": "val" if is_validation_seed(seed) else "train"}
    return SynthScene(seed=seed, views=views, scale=float(scale), overlap=overlap, info=info)


def iter_scenes(seed0: int, n: int, split: Optional[str] = None, **kwargs) -> Iterator[SynthScene]:
    """Scenes seed0, seed0 + 1, ..., seed0 + n - 1.

    split=None: raw seeds. split="train": seeds TRAIN_SEEDS[seed0 + i] (validation seeds are never
    reached: an IndexError past the end). split="val": seeds VALIDATION_SEEDS[seed0 + i].
    Extra keyword arguments go to `make_scene`.
    """
    for i in range(n):
        if split is None:
            s = seed0 + i
        elif split == "train":
            s = TRAIN_SEEDS[seed0 + i]
        elif split in ("val", "validation"):
            s = VALIDATION_SEEDS[seed0 + i]
        else:
            raise ValueError(f"unknown split {split!r}")
        yield make_scene(s, **kwargs)


# ----------------------------------------------------------------------------------------------
# Output: COLMAP text model + images + depth maps; preview contact sheet
# ----------------------------------------------------------------------------------------------


def sample_points3d(scene: SynthScene, num_points: int = 400, seed: int = 0, tol: float = 0.01):
    """Surface points from the views' depth maps with their visibility tracks.

    Returns (xyz [P, 3], rgb [P, 3] uint8, tracks: list of [(view index, u, v)]) where a view is in
    a point's track when the point projects inside it, in front, and agrees with that view's
    depth (nearest pixel) within `tol` relative. Only points seen by >= 2 views are kept; sky
    pixels are not sampled.
    """
    rng = np.random.default_rng([scene.seed, 7, seed])
    V = scene.num_views
    per = -(-num_points // V)
    xyz, rgb, tracks = [], [], []
    for vi, v in enumerate(scene.views):
        H, W = v.depth.shape
        ys = rng.integers(0, H, per * 3)
        xs = rng.integers(0, W, per * 3)
        z = v.depth[ys, xs]
        ok = z > 0
        if v.sky is not None:  # structure from motion does not reconstruct the sky
            ok &= ~v.sky[ys, xs]
        keep = np.nonzero(ok)[0][:per]
        ys, xs, z = ys[keep], xs[keep], z[keep].astype(np.float64)
        pix = np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))], 0)
        pc = (_inv_K(v.K) @ pix) * z
        Tinv = _inv_T(v.cam_from_world)
        pw = (Tinv[:3, :3] @ pc + Tinv[:3, 3:4]).T
        obs = [[] for _ in range(len(pw))]
        for wi, w in enumerate(scene.views):
            q = pw @ w.cam_from_world[:3, :3].T + w.cam_from_world[:3, 3]
            zq = q[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (q @ w.K.T)[:, :2] / zq[:, None]
            Hw, Ww = w.depth.shape
            ok = (zq > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < Ww) & (uv[:, 1] >= 0) & (uv[:, 1] < Hw)
            ui = np.clip(np.floor(np.nan_to_num(uv[:, 0])).astype(int), 0, Ww - 1)
            vj = np.clip(np.floor(np.nan_to_num(uv[:, 1])).astype(int), 0, Hw - 1)
            dz = w.depth[vj, ui].astype(np.float64)
            vis = ok & (dz > 0) & (np.abs(zq - dz) <= tol * dz)
            if wi == vi:
                vis[:] = True
                uv = np.stack([xs + 0.5, ys + 0.5], 1).astype(float)
            for pi in np.nonzero(vis)[0]:
                obs[pi].append((wi, float(uv[pi, 0]), float(uv[pi, 1])))
        for pi in range(len(pw)):
            if len(obs[pi]) >= 2:
                xyz.append(pw[pi])
                rgb.append(v.image[ys[pi], xs[pi]])
                tracks.append(obs[pi])
    xyz = np.array(xyz).reshape(-1, 3)
    rgb = np.array(rgb, np.uint8).reshape(-1, 3)
    return xyz, rgb, tracks


def _num(x) -> str:
    """Shortest round-trip text of a number (numpy 2 scalars' repr would read 'np.float64(...)')."""
    return repr(float(x))


def write_scene_colmap(scene: SynthScene, out_dir: str, num_points: int = 400,
                       image_ext: str = ".png") -> str:
    """Write images/, depth_gt/*.npy (float32, metres) and sparse/{cameras,images,points3D}.txt.

    One PINHOLE camera per view (the views may differ in focal length). Poses are written as
    COLMAP does: world-to-camera quaternion (qw qx qy qz) and translation. Image and camera ids
    start at 1 in view order. Returns out_dir.
    """
    img_dir = os.path.join(out_dir, "images")
    dep_dir = os.path.join(out_dir, "depth_gt")
    sp_dir = os.path.join(out_dir, "sparse")
    for d in (img_dir, dep_dir, sp_dir):
        os.makedirs(d, exist_ok=True)
    names = []
    for v in scene.views:
        stem = os.path.splitext(v.name)[0]
        name = stem + image_ext
        names.append(name)
        cv2.imwrite(os.path.join(img_dir, name), v.image[..., ::-1])
        np.save(os.path.join(dep_dir, stem + ".npy"), v.depth.astype(np.float32))
    xyz, rgb, tracks = sample_points3d(scene, num_points)
    # 2D observations per image
    pts2d = [[] for _ in scene.views]
    track_idx = []
    for pid, tr in enumerate(tracks, start=1):
        elems = []
        for vi, u, v in tr:
            elems.append((vi + 1, len(pts2d[vi])))
            pts2d[vi].append((u, v, pid))
        track_idx.append(elems)
    with open(os.path.join(sp_dir, "cameras.txt"), "w") as f:
        f.write("# Camera list with one line of data per camera:\n")
        f.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"# Number of cameras: {scene.num_views}\n")
        for i, v in enumerate(scene.views, start=1):
            K = v.K
            f.write(f"{i} PINHOLE {v.width} {v.height} {_num(K[0, 0])} {_num(K[1, 1])} {_num(K[0, 2])} {_num(K[1, 2])}\n")
    with open(os.path.join(sp_dir, "images.txt"), "w") as f:
        f.write("# Image list with two lines of data per image:\n")
        f.write("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n")
        f.write("#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        n_obs = sum(len(p) for p in pts2d)
        f.write(f"# Number of images: {scene.num_views}, mean observations per image: "
                f"{n_obs / max(scene.num_views, 1)}\n")
        for i, v in enumerate(scene.views, start=1):
            q = _rot_to_quat(v.cam_from_world[:3, :3])
            t = v.cam_from_world[:3, 3]
            f.write(" ".join([str(i), *map(_num, q[:4]), *map(_num, t[:3]), str(i), names[i - 1]]) + "\n")
            f.write(" ".join(f"{_num(u)} {_num(vv)} {pid}" for u, vv, pid in pts2d[i - 1]) + "\n")
    with open(os.path.join(sp_dir, "points3D.txt"), "w") as f:
        f.write("# 3D point list with one line of data per point:\n")
        f.write("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        mean_tr = np.mean([len(t) for t in tracks]) if tracks else 0
        f.write(f"# Number of points: {len(tracks)}, mean track length: {mean_tr}\n")
        for pid, (p, c, el) in enumerate(zip(xyz, rgb, track_idx), start=1):
            tr = " ".join(f"{a} {b}" for a, b in el)
            f.write(f"{pid} {_num(p[0])} {_num(p[1])} {_num(p[2])} {int(c[0])} {int(c[1])} {int(c[2])} 0 {tr}\n")
    return out_dir


def depth_to_color(depth: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB visualisation of a depth map (inverse depth, robustly normalised)."""
    valid = depth > 0
    inv = np.zeros_like(depth, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    if valid.any():
        lo, hi = np.percentile(inv[valid], [1, 99])
        x = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    else:
        x = inv
    col = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    col[~valid] = 0
    return col


def contact_sheet(scene: SynthScene) -> np.ndarray:
    """Two rows (images, depths) of all views, [2H, V*W, 3] uint8 RGB."""
    top = np.concatenate([v.image for v in scene.views], 1)
    bot = np.concatenate([depth_to_color(v.depth) for v in scene.views], 1)
    return np.concatenate([top, bot], 0)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.synth",
                                 description="Write one synthetic multi-view scene as a COLMAP text model.")
    ap.add_argument("--out", help="output folder (required unless --bench)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--points", type=int, default=400, help="sparse points to write")
    ap.add_argument("--clean", action="store_true", help="no noise, blur, JPEG or exposure changes")
    ap.add_argument("--background", choices=["room", "outdoor"], default=None)
    ap.add_argument("--supersample", type=int, default=None,
                    help="anti-aliasing: rays per pixel per axis (default 2 when writing a scene, "
                         "1 with --bench, as for bulk training data)")
    ap.add_argument("--preview", action="store_true", help="also write preview.png (views and depths)")
    ap.add_argument("--bench", type=int, default=0, metavar="N",
                    help="only time N scenes (seeds SEED..SEED+N-1) at the given size and print s/scene")
    args = ap.parse_args(argv)
    if args.bench:
        import time

        make_scene(args.seed, 1, 32, 24)  # warm the photo cache
        t0, c0 = time.perf_counter(), time.process_time()
        for sc in iter_scenes(args.seed, args.bench, num_views=args.views, width=args.width,
                              height=args.height, photometric=not args.clean,
                              supersample=args.supersample or 1):
            pass
        wall = (time.perf_counter() - t0) / args.bench
        cpu = (time.process_time() - c0) / args.bench
        print(f"{args.bench} scenes of {args.views} views {args.width}x{args.height}: "
              f"{wall:.3f} s/scene wall, {cpu:.3f} s/scene CPU")
        return 0
    if not args.out:
        ap.error("--out is required")
    scene = make_scene(args.seed, args.views, args.width, args.height, photometric=not args.clean,
                       background=args.background, supersample=args.supersample or 2)
    write_scene_colmap(scene, args.out, num_points=args.points)
    if args.preview:
        cv2.imwrite(os.path.join(args.out, "preview.png"), contact_sheet(scene)[..., ::-1])
    z = scene.depths[0]
    print(f"wrote {args.out}: {scene.num_views} views {scene.width}x{scene.height}, "
          f"scale {scene.scale:.4g} m/unit, reference depth {z[z > 0].min():.4g}..{z.max():.4g} m, "
          f"overlap {np.round(scene.overlap, 2).tolist()}, {scene.info['background']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
