"""Blender tests: run under the PyPI bpy module (pytest) and in a real Blender binary
(`blender -b --factory-startup --python-exit-code 1 --python tests/blender/run_in_blender.py`)."""
