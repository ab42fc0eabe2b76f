"""The interactive path in a real Blender window (needs a display, e.g. Xvfb):

    xvfb-run -a blender --factory-startup --enable-event-simulate --python tests/blender/ui_session.py

Clicks Reconstruct (INVOKE_DEFAULT in the 3D View: modal operator, timer, worker thread), waits
for the result collection; clicks again and presses Esc (simulated event) during the run and
checks that the scene is unchanged; undo/redo of a finished run; then the same for Solve Cameras from Photos. Exits 0 when
all pass, 1 otherwise (prints PASS/FAIL lines like run_in_blender.py).
"""
import os
import sys
import tempfile
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))

import bpy  # noqa: E402

from tests.blender import harness as h  # noqa: E402

TMP = tempfile.mkdtemp(prefix="dels_ui_")
results = []
steps = []


def view3d():
    win = bpy.context.window_manager.windows[0]
    for area in win.screen.areas:
        if area.type == "VIEW_3D":
            region = next(r for r in area.regions if r.type == "WINDOW")
            return dict(window=win, area=area, region=region)
    raise RuntimeError("no 3D View")


def state():
    from dels_blender.operators._job import STATE
    return STATE


def wait_done(timeout=300):
    """A generator step: yields until no DELS job runs."""
    t = time.time()
    while True:
        yield 0.1
        if not state()["running"]:
            return
        if time.time() - t > timeout:
            raise TimeoutError("job did not finish")


def session():
    h.enable()
    d = h.synth_scene(os.path.join(TMP, "s"))
    bpy.ops.dels.import_colmap(directory=d["sparse"], image_directory=d["images"])
    s = h.fast_core(bpy.context.scene, sources=2)
    s.iterations, s.beta = "paper", 0.0
    h.select_only(["view_001", "view_002"])
    with bpy.context.temp_override(**view3d()):
        bpy.ops.ed.undo_push(message="setup")   # script-run operators made no undo step of their own

    # 1. a full interactive run. Every progress report the worker queues is recorded (the class
    # attribute is wrapped, so the bound method the thread takes at start is the recorder): what the
    # add-on reports does not depend on how often the host schedules the modal timer
    from dels_blender.operators._job import Job
    queued = []
    original = Job.progress

    def recording(job, fraction, message=""):
        queued.append(float(fraction))
        original(job, fraction, message)

    Job.progress = recording
    with bpy.context.temp_override(**view3d()):
        res = bpy.ops.dels.reconstruct("INVOKE_DEFAULT")
    assert res == {"RUNNING_MODAL"}, res
    assert state()["running"]
    seen = []
    t = time.time()
    while state()["running"]:
        seen.append(state()["fraction"])
        yield 0.05
        assert time.time() - t < 300
    Job.progress = original
    assert "DELS Reconstruction" in bpy.data.collections, [c.name for c in bpy.data.collections]
    # the worker: one report per search iteration and one for the fusion, never backwards, ending at 1
    assert len(set(queued)) > 5, f"too few progress reports: {queued}"
    assert queued == sorted(queued) and queued[0] == 0.0 and queued[-1] == 1.0, f"progress not 0 -> 1: {queued}"
    # the panel: at least one value between start and end reached it (a loaded host may give the
    # modal timer only a few ticks during the run, so more than that is not the add-on's property)
    assert any(0.0 < f < 1.0 for f in seen), f"progress did not move: {sorted(set(seen))[:5]}"
    assert seen == sorted(seen), f"the panel's progress went backwards: {seen}"
    results.append(("modal reconstruct finishes with progress", True, f"{time.time() - t:.1f} s"))
    shot = os.environ.get("DELS_UI_SCREENSHOT")
    if shot:
        v = view3d()
        v["area"].spaces.active.show_region_ui = True
        cam = bpy.context.scene.objects["view_002"]
        bpy.context.view_layer.objects.active = cam
        bpy.context.scene.camera = cam
        ui = next(r for r in v["area"].regions if r.type == "UI")
        # show our panels in the visible sidebar tab (active_panel_category is read-only)
        from dels_blender import panels
        for cls in reversed(panels.classes):
            bpy.utils.unregister_class(cls)
        for cls in panels.classes:
            cls.bl_category = "Item"
            bpy.utils.register_class(cls)
        win = bpy.context.window_manager.windows[0]
        win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=20, y=20)
        win.event_simulate(type="LEFTMOUSE", value="PRESS", x=20, y=20)   # closes the splash
        win.event_simulate(type="LEFTMOUSE", value="RELEASE", x=20, y=20)
        yield 0.5
        ui.tag_redraw()
        with bpy.context.temp_override(**v):
            bpy.ops.dels.use_camera(camera="view_002")
            bpy.ops.dels.show_depth(kind="DEPTH")
        yield 1.0
        import shutil
        import subprocess
        if shutil.which("import"):              # ImageMagick grabs the X display
            subprocess.run(["import", "-window", "root", shot], check=False)
        else:
            with bpy.context.temp_override(**view3d()):
                bpy.ops.screen.screenshot(filepath=shot)
        with bpy.context.temp_override(**view3d()):
            bpy.ops.dels.show_depth(kind="PHOTO")
        for cls in reversed(panels.classes):
            bpy.utils.unregister_class(cls)
        for cls in panels.classes:
            cls.bl_category = "DELS"
            bpy.utils.register_class(cls)
        yield 0.2

    # 1b. the finished run is one undo step (and redo brings it back)
    with bpy.context.temp_override(**view3d()):
        bpy.ops.ed.undo()
    yield 0.2
    assert "DELS Reconstruction" not in bpy.data.collections, "undo did not remove the result"
    assert "DELS Cameras" in bpy.data.collections
    with bpy.context.temp_override(**view3d()):
        bpy.ops.ed.redo()
    yield 0.2
    assert "DELS Reconstruction" in bpy.data.collections, "redo did not bring the result back"
    results.append(("undo / redo of a reconstruction", True, "ok"))
    # undo/redo rebuilt every ID: Python references from before (the settings `s`) now point at
    # freed memory, and writing through them crashed Blender (SIGSEGV in PyObject_SetAttr)
    s = bpy.context.scene.dels_settings
    h.select_only(["view_001", "view_002"])

    # 2. Esc during a run leaves the scene as it was
    before = h.snapshot()
    s.num_sources, s.max_size, s.iterations = 3, 96, "thorough"    # long enough to press Esc
    with bpy.context.temp_override(**view3d()):
        bpy.ops.dels.reconstruct("INVOKE_DEFAULT")
    while state()["fraction"] <= 0.0 and state()["running"]:
        yield 0.02
    t = time.time()
    win = bpy.context.window_manager.windows[0]
    win.event_simulate(type="ESC", value="PRESS")
    win.event_simulate(type="ESC", value="RELEASE")
    while state()["running"]:
        yield 0.02
        assert time.time() - t < 60
    t_cancel = time.time() - t
    assert h.snapshot() == before, "scene changed by a cancelled run"
    results.append(("Esc cancels and leaves the scene unchanged", True, f"{t_cancel:.2f} s after Esc"))

    # 3. solve photos interactively
    from dels_blender import deps
    if deps.have("pycolmap"):
        p = h.synth_scene(os.path.join(TMP, "p"), **h.SOLVABLE)
        n_before = len([o for o in bpy.data.objects if o.type == "CAMERA"])
        with bpy.context.temp_override(**view3d()):
            res = bpy.ops.dels.solve_photos("INVOKE_DEFAULT", directory=p["images"])
        assert res == {"RUNNING_MODAL"}, res
        t = time.time()
        while state()["running"]:
            yield 0.05
            assert time.time() - t < 300
        n = len([o for o in bpy.data.objects if o.type == "CAMERA"]) - n_before
        assert n == 5, n
        results.append(("modal solve photos imports 5 cameras", True, f"{time.time() - t:.1f} s"))


def driver():
    gen = session()

    def tick():
        try:
            return next(gen)
        except StopIteration:
            finish(0)
        except BaseException:
            results.append(("session", False, traceback.format_exc()))
            finish(1)
        return None
    bpy.app.timers.register(tick, first_interval=1.0)


def finish(code):
    for name, ok, info in results:
        print(f"{'PASS' if ok else 'FAIL'} ui::{name} ({info})", flush=True)
    print(f"\nUI session on Blender {bpy.app.version_string}: "
          f"{'all passed' if code == 0 else 'FAILED'}", flush=True)
    os._exit(code)


if __name__ == "__main__":
    if bpy.app.background:
        print("ui_session.py needs a window (run without -b, e.g. under xvfb-run)")
        sys.exit(1)
    driver()
