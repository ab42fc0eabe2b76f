"""Long jobs: the work runs in a worker thread that never touches bpy; the main thread drains a
queue from a modal timer, drives window_manager.progress_* and the panel's progress line, and
Esc cancels. Under `blender -b` (or from scripts calling execute) the same work runs synchronously
with console progress."""
from __future__ import annotations

import queue
import sys
import threading
import time
import traceback

import bpy

from ..core.errors import Cancelled, DelsError

# what the panel shows; module state (not scene data) so a running job never dirties the scene
STATE = {"running": False, "label": "", "fraction": 0.0, "message": "", "cancelling": False,
         "job": None}


@bpy.app.handlers.persistent
def _on_load_pre(*_args):
    """Opening another file drops modal handlers: cancel the worker and free the UI."""
    job = STATE.get("job")
    if job is not None:
        job.cancel()
    STATE.update(running=False, cancelling=False, message="", job=None)


def register():
    if _on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister():
    _on_load_pre()
    while _on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_on_load_pre)


class Job:
    """work(progress, cancel) in a daemon thread; progress(fraction, message) is queued."""

    def __init__(self, work):
        self.work = work
        self.queue: queue.Queue = queue.Queue()
        self._cancel = threading.Event()
        self.result = None
        self.error: BaseException | None = None
        self.traceback = ""
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self.thread.start()
        return self

    def _run(self):
        try:
            self.result = self.work(self.progress, self.cancelled)
        except BaseException as e:  # handed to the main thread
            self.error = e
            self.traceback = traceback.format_exc()
        finally:
            self.queue.put(("done", None))

    def progress(self, fraction, message=""):
        self.queue.put(("progress", (float(fraction), str(message))))

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def cancel(self):
        self._cancel.set()

    def drain(self):
        """-> (last progress or None, done: bool)."""
        last, done = None, False
        while True:
            try:
                kind, payload = self.queue.get_nowait()
            except queue.Empty:
                break
            if kind == "progress":
                last = payload
            else:
                done = True
        return last, done


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    msg = text[0] if text else ""
    if isinstance(e, DelsError):
        return msg or "DELS failed"
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


class JobOperator:
    """Mixin for operators whose work is long. Subclasses implement

    prepare(context) -> work(progress, cancel) -> result   (main thread; raise DelsError)
    finish(context, result) -> None                          (main thread; builds Blender data)
    """

    job_label = "DELS"
    # a callable polled as the job's cancel() in synchronous runs (tests, embedding scripts)
    cancel_hook = None

    _job = None
    _timer = None

    def prepare(self, context):
        raise NotImplementedError

    def finish(self, context, result):
        raise NotImplementedError

    @classmethod
    def busy(cls) -> bool:
        return STATE["running"]

    def _prepare_or_report(self, context):
        """The job's work, or None after a one-line report (another job runs, or bad input)."""
        if STATE["running"]:
            self.report({"ERROR"}, "Another DELS job is running")
            return None
        try:
            return self.prepare(context)
        except DelsError as e:
            self.report({"ERROR"}, one_line(e))
            return None

    # -- synchronous path -------------------------------------------------------------------
    def execute(self, context):
        if getattr(self, "_modal_after_select", False):
            # came back from the file browser of an interactive invoke: run as a modal job
            self._modal_after_select = False
            return self.start_modal(context)
        work = self._prepare_or_report(context)
        if work is None:
            return {"CANCELLED"}
        last = [0.0]

        def progress(fraction, message=""):
            now = time.monotonic()
            if now - last[0] > 0.5 or fraction >= 1.0:
                last[0] = now
                print(f"[{self.job_label}] {100 * fraction:5.1f}% {message}", flush=True)

        hook = type(self).cancel_hook
        cancel = hook if hook is not None else (lambda: False)
        STATE.update(running=True, label=self.job_label, fraction=0.0, message="", cancelling=False)
        try:
            result = work(progress, cancel)
        except BaseException as e:
            STATE["running"] = False
            return self._failed(e, traceback.format_exc())
        STATE["running"] = False
        return self._finish(context, result)

    # -- interactive path -------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        return self.start_modal(context)

    def start_modal(self, context):
        work = self._prepare_or_report(context)
        if work is None:
            return {"CANCELLED"}
        self._job = Job(work).start()
        STATE.update(running=True, label=self.job_label, fraction=0.0, message="Starting...",
                     cancelling=False, job=self._job)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        self._status(context)
        return {"RUNNING_MODAL"}

    def _status(self, context):
        text = f"{STATE['label']}: {100 * STATE['fraction']:.0f}% {STATE['message']}"
        text += "  (cancelling...)" if STATE["cancelling"] else "  (Esc to cancel)"
        try:
            context.workspace.status_text_set(text)
        except Exception:
            pass
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                if area.type in {"VIEW_3D", "STATUSBAR"}:
                    area.tag_redraw()

    def _cleanup(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        try:
            context.workspace.status_text_set(None)
        except Exception:
            pass
        STATE.update(running=False, cancelling=False, message="", job=None)
        for window in wm.windows:
            for area in window.screen.areas:
                area.tag_redraw()

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            STATE["cancelling"] = True
            self._status(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        last, done = job.drain()
        if last is not None:
            STATE["fraction"], STATE["message"] = last
            context.window_manager.progress_update(int(1000 * max(0.0, min(1.0, last[0]))))
            self._status(context)
        if not done and job.thread.is_alive():
            return {"PASS_THROUGH"}
        job.thread.join()
        self._cleanup(context)
        if job.error is not None:
            return self._failed(job.error, job.traceback)
        if job.cancelled():
            self.report({"WARNING"}, f"{self.job_label} cancelled")
            return {"CANCELLED"}
        return self._finish(context, job.result)

    # -- shared -------------------------------------------------------------------------------
    def _failed(self, e, tb):
        if isinstance(e, Cancelled):
            self.report({"WARNING"}, f"{self.job_label} cancelled")
            return {"CANCELLED"}
        if not isinstance(e, DelsError):
            print(tb, file=sys.stderr)          # the console gets the traceback, the UI one line
        self.report({"ERROR"}, one_line(e))
        return {"CANCELLED"}

    def _finish(self, context, result):
        try:
            self.finish(context, result)
        except DelsError as e:
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        return {"FINISHED"}
