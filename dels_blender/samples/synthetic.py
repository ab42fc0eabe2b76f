"""The project's own sample scene (no downloads): a textured ground plane with a box and a
sphere, seen by cameras on an arc. Exact depth, photos and a COLMAP text model, pure numpy
(a ray caster), used by the tests and for the shipped sample:

    python -m dels_blender.samples.synthetic OUT_DIR [--views 8] [--width 480] [--height 360]

World axes: z up. Cameras: OpenCV axes (x right, y down, z forward), COLMAP pixel centres.
"""
from __future__ import annotations

import os

import numpy as np

BOX_MIN = np.array([-0.45, -0.35, 0.0])
BOX_MAX = np.array([0.35, 0.45, 0.7])
SPHERE_C = np.array([0.9, -0.6, 0.35])
SPHERE_R = 0.35
GROUND = 2.5      # ground plane extends over |x|, |y| < GROUND


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def rig(n_views=4, W=96, H=72, radius=3.2, height=2.2, spread=1.2, f=None):
    """n cameras on an arc (spread radians wide) looking at the box -> list of (K, T)."""
    f = f or 0.95 * W
    K = np.array([[f, 0, W / 2 + 0.3], [0, f * 1.0, H / 2 - 0.2], [0, 0, 1.0]])
    cams = []
    for i in range(n_views):
        a = -spread / 2 + spread * i / max(1, n_views - 1) + 0.4
        C = np.array([radius * np.cos(a), radius * np.sin(a), height])
        cams.append((K.copy(), look_at(C, (0.1, 0.0, 0.3))))
    return cams


def _texture(X: np.ndarray) -> np.ndarray:
    """World points [N, 3] -> colours [N, 3] in [0, 1]: multi-scale sines and a checker."""
    rng = np.random.default_rng(7)
    out = np.zeros((len(X), 3))
    for scale in (3.0, 7.0, 17.0, 31.0):
        for _ in range(3):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            ph = rng.uniform(0, 2 * np.pi)
            w = rng.uniform(0.4, 1.0, size=3)
            out += np.sin(scale * X @ d + ph)[:, None] * w / scale ** 0.5
    chk = (np.floor(X[:, 0] * 4) + np.floor(X[:, 1] * 4) + np.floor(X[:, 2] * 4)) % 2
    out = 0.5 + 0.22 * out + 0.12 * (chk[:, None] - 0.5)
    return np.clip(out, 0, 1)


def render(K, T, W, H):
    """-> (rgb [H, W, 3] uint8, depth [H, W] float32, 0 where the ray hits nothing)."""
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays_c = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])   # z = 1
    d = (R.T @ rays_c).T                                                              # [N, 3]
    best = np.full(H * W, np.inf)
    # ground z = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -C[2] / d[:, 2]
        P = C + tg[:, None] * d
        ok = (tg > 0) & (np.abs(P[:, 0]) < GROUND) & (np.abs(P[:, 1]) < GROUND)
        best = np.where(ok, tg, best)
        # sphere
        oc = C - SPHERE_C
        b = d @ oc
        a = (d * d).sum(1)
        disc = b * b - a * (oc @ oc - SPHERE_R ** 2)
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
        ok = (disc > 0) & (ts > 0) & (ts < best)
        best = np.where(ok, ts, best)
        # box (slabs)
        t1 = (BOX_MIN - C) / d
        t2 = (BOX_MAX - C) / d
        tn = np.minimum(t1, t2).max(1)
        tf = np.maximum(t1, t2).min(1)
        ok = (tn <= tf) & (tn > 0) & (tn < best)
        best = np.where(ok, tn, best)
    hit = np.isfinite(best)
    X = C + np.where(hit, best, 0)[:, None] * d
    col = np.where(hit[:, None], _texture(X), np.array([0.55, 0.6, 0.7]))
    rgb = (col.reshape(H, W, 3) * 255 + 0.5).astype(np.uint8)
    depth = np.where(hit, best, 0.0).reshape(H, W).astype(np.float32)   # t along z=1 rays = depth
    return rgb, depth


def _project(K, T, X):
    x = X @ T[:3, :3].T + T[:3, 3]
    uv = x[:, :2] / x[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    return uv, x[:, 2]


def make_scene(root: str, n_views=4, W=96, H=72, n_points=300, distorted=False, **kw) -> dict:
    """Write root/images/view_XX.png and root/sparse/ (COLMAP text). Returns a description."""
    import cv2
    from dels_blender.core.io.colmap import write_colmap_text
    from dels_blender.core.scene import Scene, View

    img_dir = os.path.join(root, "images")
    sparse = os.path.join(root, "sparse")
    os.makedirs(img_dir, exist_ok=True)
    cams = rig(n_views, W, H, **kw)
    renders = [render(K, T, W, H) for K, T in cams]
    names = [f"view_{i:02d}.png" for i in range(n_views)]
    for name, (rgb, _) in zip(names, renders):
        cv2.imwrite(os.path.join(img_dir, name), rgb[..., ::-1])
    # sparse points: surface points of view 0, kept where >= 2 views see them unoccluded
    rng = np.random.default_rng(3)
    K0, T0 = cams[0]
    d0 = renders[0][1]
    vv, uu = np.nonzero(d0 > 0)
    pick = rng.choice(len(vv), size=min(n_points, len(vv)), replace=False)
    uv = np.stack([uu[pick] + 0.5, vv[pick] + 0.5], 1)
    z = d0[vv[pick], uu[pick]].astype(np.float64)
    xc = np.concatenate([(uv - K0[:2, 2]) / [K0[0, 0], K0[1, 1]] * z[:, None], z[:, None]], 1)
    X = (xc - T0[:3, 3]) @ T0[:3, :3]
    seen = []
    for (K, T), (_, dep) in zip(cams, renders):
        p, zz = _project(K, T, X)
        inside = (p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H) & (zz > 0)
        ok = np.zeros(len(X), bool)
        iu = np.clip(p[:, 0].astype(int), 0, W - 1)
        iv = np.clip(p[:, 1].astype(int), 0, H - 1)
        ok[inside] = np.abs(dep[iv[inside], iu[inside]] - zz[inside]) < 0.02 * zz[inside]
        seen.append(ok)
    keep = np.stack(seen).sum(0) >= 2
    ids = np.nonzero(keep)[0].astype(np.int64) + 1
    views = [View(name=n, K=K, cam_from_world=T, width=W, height=H,
                  points3D=X[keep & s], point_ids=ids[s[keep]])
             for n, (K, T), s in zip(names, cams, seen)]
    write_colmap_text(Scene(views), sparse)
    if distorted:
        # the same cameras as OPENCV with a tiny distortion: not pinhole, so it goes through
        # pycolmap's undistortion, which must give (nearly) the same pinhole cameras back
        path = os.path.join(sparse, "cameras.txt")
        lines = []
        for line in open(path):
            tok = line.split()
            if tok and not line.startswith("#") and tok[1] == "PINHOLE":
                line = " ".join([tok[0], "OPENCV", *tok[2:], "0.0005", "0", "0", "0"]) + "\n"
            lines.append(line)
        open(path, "w").writelines(lines)
    return dict(root=root, images=img_dir, sparse=sparse, names=names, cams=cams,
                renders=renders, points=X[keep], W=W, H=H)


def main(argv=None):
    import argparse
    p = argparse.ArgumentParser(description="write the synthetic sample scene")
    p.add_argument("out")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--spread", type=float, default=1.4, help="arc of the cameras in radians")
    a = p.parse_args(argv)
    d = make_scene(a.out, n_views=a.views, W=a.width, H=a.height, n_points=2000, spread=a.spread)
    np.savez_compressed(os.path.join(a.out, "depth_gt.npz"),
                        depth=np.stack([r[1] for r in d["renders"]]), names=np.array(d["names"]))
    print(f"wrote {len(d['names'])} photos and a COLMAP model with {len(d['points'])} points "
          f"to {a.out}")


if __name__ == "__main__":
    main()
