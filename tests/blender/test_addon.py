"""The extension as a package: register/unregister cleanly; build, validate, install the zip,
enable, disable and uninstall it."""
import os
import sys

import bpy

from . import harness as h

OUR_TYPES = ("DELS_OT_reconstruct", "DELS_OT_import_colmap", "DELS_OT_solve_photos",
             "DELS_OT_show_depth", "DELS_OT_apply_preset", "VIEW3D_PT_dels_reconstruct",
             "VIEW3D_PT_dels_cameras", "VIEW3D_PT_dels_preview", "DELS_OT_install_dependencies")


def _registered():
    return [t for t in OUR_TYPES if hasattr(bpy.types, t)]


def test_core_imports_without_blender_side():
    """`import dels_blender` and the core need no bpy (a plain Python process checks it)."""
    import subprocess
    import dels_blender
    src = open(dels_blender.__file__).read()
    assert "import bpy" not in src.split("def register")[0]
    if h.in_real_blender():
        import shutil
        py = shutil.which("python3")
        if py is None:
            h.skip("no python3 next to this Blender")
    else:
        py = sys.executable
    code = ("import sys; import dels_blender, dels_blender.core.mesh, dels_blender.core.config, "
            "dels_blender.core.depth_colors, dels_blender.deps; "
            "assert 'bpy' not in sys.modules and 'mathutils' not in sys.modules; print('ok')")
    r = subprocess.run([py, "-c", code], cwd=h.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout + r.stderr


def test_register_unregister_cleanly():
    h.fresh()
    assert set(_registered()) == set(OUR_TYPES)
    assert hasattr(bpy.types.Scene, "dels_settings")
    assert bpy.ops.dels.import_colmap.poll()
    h.disable()
    try:
        assert _registered() == []
        assert not hasattr(bpy.types.Scene, "dels_settings")
    finally:
        h.enable()
    assert set(_registered()) == set(OUR_TYPES)


def test_build_validate_install_enable_disable_zip(tmp_path):
    sys.path.insert(0, os.path.join(h.ROOT, ".ci"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    z = build_extension.build(str(tmp_path / "dist"))
    import zipfile
    names = zipfile.ZipFile(z).namelist()
    assert "blender_manifest.toml" in names and "core/pipeline.py" in names
    assert not [n for n in names if "tests/" in n or "__pycache__" in n or n.endswith(".pyc")]
    h.fresh()
    h.disable()
    module = "bl_ext.user_default.dels_blender"
    try:
        assert _registered() == []
        bpy.ops.extensions.package_install_files(filepath=z, repo="user_default",
                                                 enable_on_install=True)
        assert module in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
        assert set(_registered()) == set(OUR_TYPES)
        assert hasattr(bpy.types.Scene, "dels_settings")
        mod = sys.modules[module]
        assert os.path.isfile(os.path.join(os.path.dirname(mod.__file__), "core", "pipeline.py"))
        prefs = bpy.context.preferences.addons[module].preferences
        assert prefs.device == "auto" and prefs.threads == 0
        from importlib import import_module
        sp = import_module(module + ".preferences").site_packages_dir()
        assert "dels_blender" in sp and "site-packages" in sp
        _reconstruct_with(module, tmp_path)
        bpy.ops.preferences.addon_disable(module=module)
        assert module not in bpy.context.preferences.addons
        assert _registered() == []
        assert not hasattr(bpy.types.Scene, "dels_settings")
        bpy.ops.preferences.addon_enable(module=module)
        assert set(_registered()) == set(OUR_TYPES)
        bpy.ops.preferences.addon_disable(module=module)
        bpy.ops.extensions.package_uninstall(repo_directory=_repo_dir("user_default"),
                                             pkg_id="dels_blender")
        assert _registered() == []
    finally:
        if module in bpy.context.preferences.addons:
            bpy.ops.preferences.addon_disable(module=module)
        h.enable()
    assert set(_registered()) == set(OUR_TYPES)


def _repo_dir(module):
    for repo in bpy.context.preferences.extensions.repos:
        if repo.module == module:
            return repo.directory
    raise AssertionError(f"no extension repository {module}")


def test_dependency_status_and_install_command():
    from dels_blender import deps
    h.fresh()
    assert deps.have("numpy") and not deps.have("surely_not_a_module_dels")
    cmd = deps.pip_command("/py", "/target", "1.26.4")
    assert cmd[:4] == ["/py", "-m", "pip", "install"] and "--target" in cmd and "/target" in cmd
    assert {"torch", "opencv-python-headless", "pycolmap", "safetensors"} <= set(cmd)
    assert "numpy==1.26.4" in cmd                         # keeps Blender's numpy
    if not bpy.app.online_access:
        assert not bpy.ops.dels.install_dependencies.poll()
    deps.SIMULATE_MISSING.add("torch")
    try:
        assert "Install dependencies" in deps.torch_missing_reason()
        assert not bpy.ops.dels.reconstruct.poll()
        assert bpy.ops.dels.import_colmap.poll()           # cameras in need no torch
    finally:
        deps.SIMULATE_MISSING.clear()


def _reconstruct_with(module, tmp_path):
    """The installed extension (its own copy of the core, relative imports) runs end to end."""
    from dels_blender import deps
    d = h.import_synth(tmp_path)
    assert len([o for o in bpy.context.scene.objects if o.type == "CAMERA"]) == len(d["names"])
    if not deps.have("torch"):
        return
    h.fast_core(bpy.context.scene, max_size=48, prefs_module=module)
    h.select_only(["view_001"])
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    coll = bpy.data.collections["DELS Reconstruction"]
    assert len(coll.objects["DELS points view_001"].data.vertices) > 0
    mods = [m for m in sys.modules if m.startswith(module + ".core.pipeline")]
    assert mods, "the extension's own core ran"


def test_install_dependencies_worker_reports_pip_failure_in_one_line(tmp_path):
    """The pip worker (a stand-in pip command, no network): progress lines and a one-line error."""
    import types
    from dels_blender import deps, preferences
    h.fresh()
    orig = deps.pip_command
    script = ("print('Collecting torch'); print('ERROR: No matching distribution found for torch');"
              "raise SystemExit(1)")
    deps.pip_command = lambda py, target, np_version: [sys.executable, "-c", script]
    try:
        fake = types.SimpleNamespace(reports=[])
        fake.report = lambda kind, msg: fake.reports.append((set(kind), msg))
        target = preferences.DELS_OT_install_dependencies._start(fake)
        preferences._install["thread"].join(60)
        res = preferences.DELS_OT_install_dependencies._finish(fake, target)
        assert res == {"CANCELLED"}
        assert fake.reports[-1] == ({"ERROR"}, "pip failed (1): ERROR: No matching distribution found for torch")
        assert "Collecting torch" in preferences._install["lines"]
        deps.pip_command = lambda py, target, np_version: [sys.executable, "-c", "print('ok')"]
        target = preferences.DELS_OT_install_dependencies._start(fake)
        preferences._install["thread"].join(60)
        assert preferences.DELS_OT_install_dependencies._finish(fake, target) == {"FINISHED"}
        assert target in sys.path
    finally:
        deps.pip_command = orig
        preferences._install.update(running=False, error=None, lines=[])


def test_every_core_switch_has_a_panel_setting_that_reaches_its_option():
    """core/switches.py's steps, each with the settings property the batch script sets and to_config reads."""
    from dels_blender.core.switches import SWITCHES
    from dels_blender.properties import SWITCH_SETTINGS
    h.fresh()
    s = bpy.context.scene.dels_settings
    assert set(SWITCH_SETTINGS) == {sw.field for sw in SWITCHES}
    for sw in SWITCHES:
        prop = SWITCH_SETTINGS[sw.field]
        assert getattr(s, prop) is True, prop
        setattr(s, prop, False)
        cfg = s.to_config()
        assert getattr(getattr(cfg, sw.options), sw.field) is False, sw
        others = [o for o in SWITCHES if o is not sw]
        assert all(getattr(getattr(cfg, o.options), o.field) is True for o in others), sw
        setattr(s, prop, True)


def test_a_preset_button_sets_the_switched_steps_and_the_panel_knows_which_is_set():
    """dels.apply_preset: core/switches.py's presets as one click; the settings tell which preset they match."""
    from dels_blender.core.switches import PRESETS
    from dels_blender.properties import SWITCH_SETTINGS
    h.fresh()
    s = bpy.context.scene.dels_settings
    assert s.preset_name() == "full"
    assert bpy.ops.dels.apply_preset(preset="fast") == {"FINISHED"}
    assert s.preset_name() == "fast"
    cfg = s.to_config()
    assert (cfg.search.second_search, cfg.search.multiview) == (False, False)
    assert cfg.search.refiner and cfg.fusion.cross_view and cfg.fusion.propagate
    s.propagation = False      # a step switched by hand: no preset matches
    assert s.preset_name() == ""
    assert bpy.ops.dels.apply_preset(preset="full") == {"FINISHED"}
    assert s.preset_name() == "full"
    assert all(getattr(s, prop) for prop in SWITCH_SETTINGS.values())
    for p in PRESETS:
        s.apply_preset(p.name)
        assert s.preset_name() == p.name
        off = {f for f, prop in SWITCH_SETTINGS.items() if not getattr(s, prop)}
        assert off == set(p.off), p
    s.apply_preset("full")
