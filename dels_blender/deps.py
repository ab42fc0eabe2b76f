"""Optional Python dependencies (torch, opencv, pycolmap): where they are and what is there.

No bpy at module level; the Blender side adds the extension's private site-packages folder to
sys.path at registration so that dependencies installed with "Install dependencies" are found.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys

# import name -> pip requirement
PACKAGES = {
    "torch": "torch",
    "cv2": "opencv-python-headless",
    "pycolmap": "pycolmap",
    "safetensors": "safetensors",
}
_DIST = dict(PACKAGES)
_TORCH_INFO: dict | None = None
# tests set names here to simulate a missing dependency
SIMULATE_MISSING: set[str] = set()


def have(name: str) -> bool:
    """True when the module can be imported (checked without importing it)."""
    if name in SIMULATE_MISSING:
        return False
    if name in sys.modules:
        return True
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def version(name: str) -> str | None:
    if not have(name):
        return None
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__version__", None):
        return str(mod.__version__)
    from importlib import metadata
    for dist in (_DIST.get(name, name), "opencv-python", "opencv-contrib-python"):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return "installed"


def torch_info(refresh: bool = False) -> dict:
    """{'version', 'cuda': bool, 'device': str}; imports torch (slow the first time)."""
    global _TORCH_INFO
    if _TORCH_INFO is not None and not refresh:
        return _TORCH_INFO
    if not have("torch"):
        _TORCH_INFO = {"version": None, "cuda": False, "device": "torch missing"}
        return _TORCH_INFO
    try:
        import torch
        cuda = bool(torch.cuda.is_available())
        dev = torch.cuda.get_device_name(0) if cuda else "CPU"
        _TORCH_INFO = {"version": torch.__version__, "cuda": cuda,
                       "device": f"CUDA {torch.version.cuda}, {dev}" if cuda else "CPU only"}
    except Exception as e:  # a broken install should not break the UI
        _TORCH_INFO = {"version": None, "cuda": False, "device": f"torch broken: {e}".splitlines()[0]}
    return _TORCH_INFO


def torch_missing_reason() -> str | None:
    """One line for tooltips / reports, or None when torch is importable."""
    if have("torch"):
        return None
    return ("PyTorch is not installed: Edit > Preferences > Add-ons > DELS-MVS > "
            "Install dependencies")


def add_site_packages(path: str) -> None:
    if path and path not in sys.path:
        sys.path.append(path)
        importlib.invalidate_caches()


def pip_command(python: str, target: str, numpy_version: str | None) -> list[str]:
    """pip command installing the dependencies into `target`, keeping Blender's numpy."""
    cmd = [python, "-m", "pip", "install", "--upgrade", "--target", target,
           "--disable-pip-version-check", "--no-input", "--progress-bar", "off"]
    cmd += list(PACKAGES.values())
    if numpy_version:
        # opencv must be built against the numpy Blender ships; pinning it makes pip choose so
        cmd.append(f"numpy=={numpy_version}")
    return cmd
