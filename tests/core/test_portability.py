"""Platform independence of the core: no Unix-only imports on the way, a light package import."""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_peak_memory_is_none_without_the_resource_module(monkeypatch):
    from dels_blender.core import pipeline
    peak = pipeline._peak_rss_gb()
    assert peak is None or peak > 0          # None only where `resource` is missing
    monkeypatch.setitem(sys.modules, "resource", None)      # as on Windows: import fails
    assert pipeline._peak_rss_gb() is None


def test_core_package_import_is_light():
    code = ("import sys, dels_blender.core as c; assert c.__doc__; "
            "heavy = [m for m in ('bpy', 'torch', 'cv2', 'numpy') if m in sys.modules]; "
            "assert not heavy, heavy; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout + r.stderr
