"""DELS-MVS core: pure numpy/torch multi-view stereo (no bpy); import its submodules directly."""
