"""pytest side of the Blender tests: needs the `bpy` module (PyPI); skipped without it."""
import os
import sys
import tempfile

_USER = tempfile.mkdtemp(prefix="dels_blender_user_")
# keep Blender's user config/extensions out of the real home folder (read when bpy starts)
os.environ.setdefault("BLENDER_USER_RESOURCES", _USER)

try:
    import bpy  # noqa: F401  (the bpy module must load before the tests are collected)
except ImportError:
    collect_ignore_glob = ["test_*.py"]


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """The add-on sets torch's CPU threads from its preferences; don't leak that to other tests."""
    torch = sys.modules.get("torch")
    n = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and n is not None and torch.get_num_threads() != n:
        torch.set_num_threads(n)
