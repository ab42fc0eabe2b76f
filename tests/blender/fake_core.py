"""A stand-in for core.pipeline.reconstruct with exact depth from the synthetic scene, so the
Blender side (objects, attributes, images, cancel, naming) is tested independently of the
network. It honours progress/cancel like the real one (cancel checked every "iteration")."""
from __future__ import annotations

import time

import numpy as np

from dels_blender.core.errors import Cancelled, DelsError
from dels_blender.core.results import PointCloud, ReconstructionResult, ViewResult

from dels_blender.samples import synthetic as synth

CALLS = []


def _points(depth, conf, image, K, T):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    xc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    X = (xc - T[:3, 3]) @ T[:3, :3]
    return PointCloud(X.astype(np.float32), image[v, u].copy(), conf[v, u].astype(np.float32),
                      np.zeros((len(z), 3), np.float32))


def reconstruct(scene, config, progress=None, cancel=None, iteration_seconds=0.0):
    CALLS.append((scene, config))
    report = progress or (lambda f, m: None)
    refs = config.refs or scene.names()
    for r in refs:
        if r not in scene.names():
            raise DelsError(f"reference image(s) not in the model: {r}")
    out = []
    n_it = 4
    for i, r in enumerate(refs):
        v = scene.view(r)
        W, H, K = v.width, v.height, v.K.copy()
        if config.max_size and max(W, H) > config.max_size:
            s = config.max_size / max(W, H)
            nw, nh = int(round(W * s)), int(round(H * s))
            K = np.diag([nw / W, nh / H, 1.0]) @ K
            W, H = nw, nh
        W, H = W // 8 * 8, H // 8 * 8           # the core crops to a multiple of 8
        for it in range(n_it):
            if cancel is not None and cancel():
                raise Cancelled()
            time.sleep(iteration_seconds)
            report((i * n_it + it + 1) / (len(refs) * n_it), f"view {i + 1}/{len(refs)} {r}")
        rgb, depth = synth.render(K, v.cam_from_world, W, H)
        conf = np.clip(0.3 + 0.7 * (np.arange(W)[None, :] / W) + 0 * depth, 0, 1).astype(np.float32)
        pts = _points(depth, conf, rgb, K, v.cam_from_world)
        out.append(ViewResult(r, depth, conf, K, v.cam_from_world.copy(), rgb, [], 0.01, pts))
    fused = PointCloud(*(np.concatenate([getattr(o.points, f) for o in out])
                         for f in ("xyz", "rgb", "confidence", "normal")))
    return ReconstructionResult(out, fused, {"refs": refs})


class installed:
    """with fake_core.installed(): ... -> dels.reconstruct uses the stand-in."""

    def __init__(self, iteration_seconds=0.0):
        self.iteration_seconds = iteration_seconds

    def __enter__(self):
        import sys
        mod = sys.modules["dels_blender.operators.reconstruct"]
        self.mod, self.orig = mod, mod._pipeline
        secs = self.iteration_seconds
        mod._pipeline = lambda: (lambda *a, **k: reconstruct(*a, iteration_seconds=secs, **k))
        from dels_blender import deps
        self.sim = set(deps.SIMULATE_MISSING)
        CALLS.clear()
        return self

    def __exit__(self, *exc):
        self.mod._pipeline = self.orig
        return False
