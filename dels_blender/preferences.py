"""Add-on preferences: dependency status and install, device, weights file, CPU threads."""

import os
import sys
import threading

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from . import deps

ADDON_ID = __package__

_install = {"running": False, "lines": [], "error": None, "done": False, "thread": None}


def site_packages_dir(create: bool = False) -> str:
    """The extension's private folder for pip-installed dependencies."""
    try:
        return bpy.utils.extension_path_user(ADDON_ID, path="site-packages", create=create)
    except ValueError:
        # not installed as an extension (a development checkout registered directly)
        base = bpy.utils.user_resource("SCRIPTS", path=os.path.join("dels_blender", "site-packages"),
                                       create=create)
        return base


def get_prefs(context=None):
    """The add-on preferences, or None when registered outside the add-on system."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon else None


class DELS_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    device: EnumProperty(
        name="Device",
        description="Where the network runs",
        items=[("auto", "Auto", "CUDA when available, else CPU"),
               ("cpu", "CPU", "Always run on the CPU"),
               ("cuda", "CUDA", "Run on an NVIDIA GPU (fails when none is available)")],
        default="auto")
    weights_path: StringProperty(
        name="Weights", subtype="FILE_PATH", default="",
        description="Trained DELS-MVS weights file (empty: the weights bundled with the add-on)")
    threads: IntProperty(
        name="CPU Threads", default=0, min=0, max=256,
        description="Torch CPU threads (0: torch's default)")

    def draw(self, context):
        layout = self.layout
        box = layout.box()
        box.label(text="Dependencies", icon="PACKAGE")
        col = box.column(align=True)
        for name, label in (("torch", "PyTorch"), ("cv2", "OpenCV"), ("pycolmap", "pycolmap")):
            v = deps.version(name)
            col.label(text=f"{label}: {v if v else 'not found'}",
                      icon="CHECKMARK" if v else "ERROR")
        if deps.have("torch"):
            info = deps._TORCH_INFO
            row = box.row()
            row.label(text=f"Compute: {info['device']}" if info else "Compute: not checked yet")
            row.operator("dels.check_torch", text="Check", icon="FILE_REFRESH")
        row = box.row()
        if _install["running"]:
            row.label(text=(_install["lines"][-1] if _install["lines"] else "Installing..."),
                      icon="SORTTIME")
        else:
            row.operator("dels.install_dependencies", icon="IMPORT")
            if _install["error"]:
                box.label(text=_install["error"], icon="ERROR")
        box.label(text=f"Installed into: {site_packages_dir()}")
        layout.prop(self, "device")
        layout.prop(self, "weights_path")
        layout.prop(self, "threads")


class DELS_OT_check_torch(bpy.types.Operator):
    """Import PyTorch and report its version and whether CUDA is available"""
    bl_idname = "dels.check_torch"
    bl_label = "Check PyTorch"

    def execute(self, context):
        info = deps.torch_info(refresh=True)
        self.report({"INFO"}, f"torch {info['version']}: {info['device']}")
        return {"FINISHED"}


class DELS_OT_install_dependencies(bpy.types.Operator):
    """Download and install torch, opencv and pycolmap into this add-on's own folder (needs online access)"""
    bl_idname = "dels.install_dependencies"
    bl_label = "Install Dependencies"

    _timer = None

    @classmethod
    def poll(cls, context):
        if _install["running"]:
            cls.poll_message_set("An installation is already running")
            return False
        if not bpy.app.online_access:
            cls.poll_message_set("Online access is disabled: enable it in Preferences > System > Network")
            return False
        return True

    def _start(self):
        import numpy
        target = site_packages_dir(create=True)
        cmd = deps.pip_command(sys.executable, target, numpy.__version__)
        _install.update(running=True, lines=["Starting pip..."], error=None, done=False)

        def work():
            import subprocess
            try:
                import importlib.util
                if importlib.util.find_spec("pip") is None:
                    _install["lines"].append("Installing pip...")
                    subprocess.run([sys.executable, "-m", "ensurepip", "--upgrade"],
                                   capture_output=True, timeout=600)
                proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, bufsize=1)
                tail = []
                for line in proc.stdout:
                    line = line.strip()
                    if line:
                        tail.append(line)
                        del tail[:-20]
                        _install["lines"].append(line[:120])
                rc = proc.wait()
                if rc != 0:
                    err = next((l for l in reversed(tail) if "ERROR" in l), tail[-1] if tail else "")
                    _install["error"] = f"pip failed ({rc}): {err}"[:200]
            except Exception as e:
                _install["error"] = f"Could not run pip: {e}".splitlines()[0]
            finally:
                _install["done"] = True

        t = threading.Thread(target=work, daemon=True)
        _install["thread"] = t
        t.start()
        return target

    def execute(self, context):
        if not bpy.app.online_access:
            self.report({"ERROR"}, "Online access is disabled: enable it in Preferences > System > Network")
            return {"CANCELLED"}
        target = self._start()
        if bpy.app.background or context.window is None:
            _install["thread"].join()
            return self._finish(target)
        self._target = target
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        wm = context.window_manager
        wm.progress_update(min(99, len(_install["lines"])))
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if not _install["done"]:
            return {"PASS_THROUGH"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        return self._finish(self._target)

    def _finish(self, target):
        _install["running"] = False
        if _install["error"]:
            self.report({"ERROR"}, _install["error"])
            return {"CANCELLED"}
        deps.add_site_packages(target)
        deps._TORCH_INFO = None
        self.report({"INFO"}, "Dependencies installed")
        return {"FINISHED"}


classes = (DELS_AP_preferences, DELS_OT_check_torch, DELS_OT_install_dependencies)


def register():
    deps.add_site_packages(site_packages_dir(create=False))
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
    p = site_packages_dir(create=False)
    # leave already imported modules alone; just stop adding the path
    if p in sys.path and not any(getattr(m, "__file__", None) and str(m.__file__).startswith(p)
                                 for m in list(sys.modules.values())):
        sys.path.remove(p)
