"""The interactive side without a window: the modal job loop (progress, Esc, finish) driven with
stand-in context/event objects, and every panel's draw() against a recording layout."""
import time
import types

import bpy

from . import harness as h


class _Rec:
    """Accepts any layout call; remembers operator ids and texts."""

    def __init__(self, log):
        self.__dict__["_log"] = log

    def __getattr__(self, name):
        def call(*a, **k):
            self._log.append((name, a, k))
            return _Rec(self._log)
        return call

    def __setattr__(self, name, value):
        self._log.append(("set", name, value))

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


class _WM:
    def __init__(self):
        self.calls = []
        self.windows = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a))


def _context():
    wm = _WM()
    ws = types.SimpleNamespace(status=[])
    ws.status_text_set = lambda t: ws.status.append(t)
    return types.SimpleNamespace(window_manager=wm, workspace=ws, window=object(), screen=None,
                                 scene=bpy.context.scene), wm, ws


def _op(work, finished):
    from dels_blender.operators._job import JobOperator

    class Op(JobOperator):
        job_label = "Test job"

        def __init__(self):
            self.reports = []

        def report(self, kind, msg):
            self.reports.append((set(kind), msg))

        def prepare(self, context):
            return work

        def finish(self, context, result):
            finished.append(result)
    return Op()


def _event(kind, value="NOTHING"):
    return types.SimpleNamespace(type=kind, value=value)


def test_modal_job_progress_and_finish():
    from dels_blender.operators._job import STATE
    h.fresh()

    def work(progress, cancel):
        for i in range(5):
            progress((i + 1) / 5, f"step {i + 1}")
            time.sleep(0.01)
        return "result"

    finished = []
    op = _op(work, finished)
    ctx, wm, ws = _context()
    assert op.start_modal(ctx) == {"RUNNING_MODAL"}
    assert STATE["running"] and any(c[0] == "modal_handler_add" for c in wm.calls)
    res = {"PASS_THROUGH"}
    for _ in range(200):
        res = op.modal(ctx, _event("TIMER"))
        if res != {"PASS_THROUGH"}:
            break
        time.sleep(0.01)
    assert res == {"FINISHED"} and finished == ["result"]
    assert any(c[0] == "progress_update" for c in wm.calls)
    assert any(c[0] == "progress_end" for c in wm.calls) and not STATE["running"]
    assert any(t and "Esc to cancel" in t for t in ws.status) and ws.status[-1] is None


def test_modal_job_esc_cancels_and_errors_are_one_line():
    from dels_blender.core.errors import Cancelled, DelsError
    from dels_blender.operators._job import STATE
    h.fresh()

    def slow(progress, cancel):
        for i in range(10000):
            if cancel():
                raise Cancelled()
            progress(i / 10000, "iter")
            time.sleep(0.002)

    finished = []
    op = _op(slow, finished)
    ctx, wm, ws = _context()
    op.start_modal(ctx)
    op.modal(ctx, _event("TIMER"))
    assert op.modal(ctx, _event("ESC", "PRESS")) == {"RUNNING_MODAL"}
    t = time.time()
    res = {"PASS_THROUGH"}
    while res == {"PASS_THROUGH"} and time.time() - t < 5:
        res = op.modal(ctx, _event("TIMER"))
        time.sleep(0.005)
    assert res == {"CANCELLED"} and not finished and not STATE["running"]
    assert op.reports[-1][0] == {"WARNING"} and "cancelled" in op.reports[-1][1]

    def bad(progress, cancel):
        raise DelsError("reference 'x' has no usable source view")

    def boom(progress, cancel):
        raise ValueError("line one\nline two")

    for work, text in ((bad, "reference 'x' has no usable source view"), (boom, "ValueError: line one")):
        op = _op(work, finished)
        ctx, wm, ws = _context()
        op.start_modal(ctx)
        res = {"PASS_THROUGH"}
        while res == {"PASS_THROUGH"}:
            res = op.modal(ctx, _event("TIMER"))
            time.sleep(0.005)
        assert res == {"CANCELLED"} and op.reports[-1] == ({"ERROR"}, text)


def test_panels_draw(tmp_path):
    from dels_blender import panels
    from dels_blender import deps
    scene = h.fresh()
    for missing in (set(), {"torch"}):
        deps.SIMULATE_MISSING.clear()
        deps.SIMULATE_MISSING.update(missing)
        for cls in panels.classes:
            log = []
            cls.draw(types.SimpleNamespace(layout=_Rec(log)), bpy.context)
            assert log, cls.__name__
    deps.SIMULATE_MISSING.clear()
    # the preset buttons, the one the settings match pressed
    log = []
    panels.VIEW3D_PT_dels_reconstruct.draw(types.SimpleNamespace(layout=_Rec(log)), bpy.context)
    presets = [(k["text"], k["depress"]) for name, a, k in log if name == "operator" and a[0] == "dels.apply_preset"]
    assert presets == [("Full", True), ("Fast", False)]
    h.import_synth(tmp_path)
    cam = [o for o in scene.objects if o.type == "CAMERA"][0]
    h.select_only([cam.name])
    h.fast_core(scene, max_size=48)
    assert bpy.ops.dels.reconstruct() == {"FINISHED"}
    log = []
    panels.VIEW3D_PT_dels_preview.draw(types.SimpleNamespace(layout=_Rec(log)), bpy.context)
    ops = [a[0] for name, a, k in log if name == "operator"]
    assert "dels.show_depth" in ops and "dels.open_image" in ops
    prefs = bpy.context.preferences.addons[h.ADDON].preferences
    log = []
    type(prefs).draw(types.SimpleNamespace(layout=_Rec(log), device="cpu"), bpy.context)
    labels = [k.get("text", "") for name, a, k in log if name == "label"]
    assert any(t.startswith("PyTorch:") for t in labels) and any("OpenCV" in t for t in labels)


def test_loading_a_file_cancels_a_running_job():
    from dels_blender.operators._job import STATE
    h.fresh()
    seen = []

    def work(progress, cancel):
        while not cancel():
            time.sleep(0.005)
        seen.append("cancelled")

    op = _op(work, [])
    ctx, wm, ws = _context()
    op.start_modal(ctx)
    assert STATE["running"]
    bpy.ops.wm.read_homefile(use_empty=True)
    assert not STATE["running"]
    op._job.thread.join(2.0)
    assert seen == ["cancelled"]
    h.enable()
    assert bpy.ops.dels.import_colmap.poll()
