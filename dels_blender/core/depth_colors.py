"""Colourise depth and confidence maps for previews (pure numpy).

Depth uses a turbo-like colormap on inverse depth (near = red, far = blue) with missing depth
(0 or non-finite) black; confidence uses the same colormap on [0, 1].
"""
from __future__ import annotations

from typing import Optional

import numpy as np

# Polynomial approximation of Google's Turbo colormap (Mikhailov 2019), x in [0, 1].
_R = (0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943)
_G = (0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604)
_B = (0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973)


def turbo(x: np.ndarray) -> np.ndarray:
    """x [...] in [0, 1] -> [..., 3] uint8 RGB."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    out = []
    for c in (_R, _G, _B):
        acc = np.zeros_like(x)
        for coef in reversed(c):
            acc = acc * x + coef
        out.append(acc)
    rgb = np.stack(out, -1)
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colorize_depth(depth: np.ndarray, near: Optional[float] = None,
                   far: Optional[float] = None) -> np.ndarray:
    """depth [H, W] (0 = none) -> [H, W, 3] uint8; inverse depth mapped between 2nd/98th percentile
    (or the given near/far) so near surfaces are warm and far ones cool; missing pixels are black."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    inv = np.zeros_like(depth)
    inv[valid] = 1.0 / depth[valid]
    lo = 1.0 / far if far else np.percentile(inv[valid], 2)
    hi = 1.0 / near if near else np.percentile(inv[valid], 98)
    span = hi - lo if hi > lo else 1.0
    x = (inv[valid] - lo) / span
    # far end starts at 0.12 (blue) so that valid far pixels are never confused with black holes
    out[valid] = turbo(0.12 + 0.88 * np.clip(x, 0.0, 1.0))
    return out


def colorize_confidence(conf: np.ndarray) -> np.ndarray:
    """confidence [H, W] in [0, 1] -> [H, W, 3] uint8 (turbo: low = blue, high = red)."""
    conf = np.asarray(conf, dtype=np.float64)
    conf = np.where(np.isfinite(conf), conf, 0.0)
    return turbo(conf)
