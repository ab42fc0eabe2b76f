"""Build and validate the extension zip with Blender's own builder (blender_ext.py, the script
behind `blender --command extension build`). Works with the PyPI bpy module or inside Blender:

    /work/venv/bin/python .ci/build_extension.py [OUT_DIR]
    blender -b --factory-startup --python .ci/build_extension.py -- [OUT_DIR]

Prints the zip path; exits non-zero when the build or validation fails.
"""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def builder() -> str:
    import bpy
    path = os.path.join(bpy.utils.system_resource("SCRIPTS"), "addons_core", "bl_pkg", "cli",
                        "blender_ext.py")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Blender's extension builder not found at {path}")
    return path


def python() -> str:
    import bpy
    exe = sys.executable
    if bpy.app.binary_path and not os.path.basename(exe).startswith("python"):
        exe = getattr(bpy.app, "python_executable", exe) or exe   # legacy builds
    return exe


def build(out_dir: str) -> str:
    os.makedirs(out_dir, exist_ok=True)
    src = os.path.join(ROOT, "dels_blender")
    script = builder()
    r = subprocess.run([python(), script, "build", "--source-dir", src, "--output-dir", out_dir],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"extension build failed: {(r.stdout + r.stderr).strip()[-2000:]}")
    zips = sorted((os.path.join(out_dir, f) for f in os.listdir(out_dir) if f.endswith(".zip")),
                  key=os.path.getmtime)
    if not zips:
        raise RuntimeError(f"extension build wrote no zip: {r.stdout}")
    z = zips[-1]
    r = subprocess.run([python(), script, "validate", z], capture_output=True, text=True)
    if r.returncode != 0 or "error" in (r.stdout + r.stderr).lower():
        raise RuntimeError(f"extension validate failed: {(r.stdout + r.stderr).strip()[-2000:]}")
    return z


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    out = argv[0] if argv else os.path.join(ROOT, "dist")
    try:
        print(build(out))
    except Exception as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
