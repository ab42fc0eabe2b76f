"""Run the tests of tests/blender inside a Blender binary:

    blender -b --factory-startup --python-exit-code 1 --python tests/blender/run_in_blender.py [-- -k NAME]

The same test functions pytest runs under the bpy module; `tmp_path` is the only fixture.
"""
import importlib
import inspect
import os
import pathlib
import shutil
import sys
import tempfile
import time
import traceback
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)


def main(argv):
    pattern = None
    if "-k" in argv:
        pattern = argv[argv.index("-k") + 1]
    tmp_root = os.environ.get("DELS_TEST_TMP") or None
    if tmp_root:
        os.makedirs(tmp_root, exist_ok=True)
    base = tempfile.mkdtemp(prefix="dels_blender_tests_", dir=tmp_root)
    names = sorted(f[:-3] for f in os.listdir(HERE) if f.startswith("test_") and f.endswith(".py"))
    passed, failed, skipped = [], [], []
    t_all = time.time()
    for modname in names:
        mod = importlib.import_module(f"tests.blender.{modname}")
        for name, fn in inspect.getmembers(mod, inspect.isfunction):
            if not name.startswith("test_") or fn.__module__ != mod.__name__:
                continue
            full = f"{modname}::{name}"
            if pattern and pattern not in full:
                continue
            tmp = pathlib.Path(tempfile.mkdtemp(dir=base))
            kwargs = {"tmp_path": tmp} if "tmp_path" in inspect.signature(fn).parameters else {}
            t0 = time.time()
            try:
                fn(**kwargs)
            except unittest.SkipTest as e:
                skipped.append(full)
                print(f"SKIP {full}: {e}", flush=True)
                continue
            except BaseException:
                failed.append(full)
                print(f"FAIL {full} ({time.time() - t0:.1f} s)\n{traceback.format_exc()}", flush=True)
                continue
            passed.append(full)
            print(f"PASS {full} ({time.time() - t0:.1f} s)", flush=True)
    import bpy
    print(f"\nBlender {bpy.app.version_string}: {len(passed)} passed, {len(failed)} failed, "
          f"{len(skipped)} skipped in {time.time() - t_all:.1f} s", flush=True)
    shutil.rmtree(base, ignore_errors=True)
    if failed:
        print("failed: " + ", ".join(failed), flush=True)
        raise SystemExit(1)


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    main(argv)
