"""Weights files: safetensors tensors + the architecture config in the metadata (never pickle)."""
from __future__ import annotations

import json
import os
from typing import Optional

import torch

from .errors import DelsError
from .models import ARCH_VERSION, READABLE_VERSIONS, DelsNet, ModelConfig

FORMAT = "dels-mvs-weights"
BUNDLED = os.path.join(os.path.dirname(__file__), "weights", "dels_mvs.safetensors")


def save_weights(model: DelsNet, path: str, info: Optional[dict] = None) -> None:
    """Write atomically (temporary name, then rename) so a crash never leaves half a file."""
    from safetensors.torch import save_file
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "config": json.dumps(model.cfg.to_dict()),
            "info": json.dumps(info or {})}
    tmp = path + ".tmp"
    save_file(state, tmp, metadata=meta)
    os.replace(tmp, path)


def read_metadata(path: str) -> dict:
    from safetensors import safe_open
    try:
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # safetensors raises its own error types for damaged files
        raise DelsError(f"weights file {path} is not a valid safetensors file ({type(e).__name__}: {str(e)[:80]})")
    if meta.get("format") != FORMAT:
        raise DelsError(f"weights file {path} is not a DELS-MVS weights file (format {meta.get('format')!r})")
    return meta


def load_weights(path: Optional[str] = None, device: str | torch.device = "cpu") -> DelsNet:
    """Build the network from the file's config and load its tensors (eval mode)."""
    from safetensors.torch import load_file
    path = path or BUNDLED
    if not os.path.isfile(path):
        raise DelsError(f"weights file not found: {path}")
    meta = read_metadata(path)
    try:
        cfg = ModelConfig.from_dict(json.loads(meta["config"]))
    except Exception:
        raise DelsError(f"weights file {path} has no readable architecture config")
    if cfg.version not in READABLE_VERSIONS:
        raise DelsError(f"weights file {path} is architecture version {cfg.version}, this code reads "
                        f"{', '.join(map(str, READABLE_VERSIONS))}")
    model = DelsNet(cfg)
    try:
        state = load_file(path, device="cpu")
    except Exception as e:
        raise DelsError(f"weights file {path} is damaged ({type(e).__name__})")
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        raise DelsError(f"weights file {path} does not match the architecture "
                        f"({len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} mis-shaped tensors)")
    model.load_state_dict(state)
    return model.to(device).eval()


def weights_info(path: Optional[str] = None) -> dict:
    meta = read_metadata(path or BUNDLED)
    return json.loads(meta.get("info", "{}"))
