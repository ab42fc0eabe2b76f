"""pytest side of the Blender tests: needs the `bpy` module (PyPI); skipped without it."""
import os
import sys
import tempfile

_USER = tempfile.mkdtemp(prefix="dels_blender_user_")
# keep Blender's user config/extensions out of the real home folder (read when bpy starts)
os.environ.setdefault("BLENDER_USER_RESOURCES", _USER)

try:
    import bpy  # noqa: F401
except ImportError:
    collect_ignore_glob = ["test_*.py"]
