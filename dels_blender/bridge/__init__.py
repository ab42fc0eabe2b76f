"""The only place that converts bpy/mathutils <-> numpy and OpenCV <-> Blender camera axes."""
