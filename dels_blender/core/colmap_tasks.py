"""Running pycolmap steps from the core and the add-on: the import with a clear message, one-line
errors, and our cancel() callback forwarded to pycolmap's CancellationToken."""
from __future__ import annotations

import threading

from .errors import DelsError


def require_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise DelsError("pycolmap is not installed: Preferences > Add-ons > DELS-MVS > "
                        "Install dependencies (or pip install pycolmap)") from None
    return pycolmap


def one_line(e: BaseException) -> str:
    """The last non-empty line of an exception's message (pycolmap's carry a file:line prefix)."""
    lines = str(e).strip().splitlines()
    return lines[-1].strip() if lines else type(e).__name__


class CancelWatch:
    """While the block runs, poll cancel() every 0.1 s and cancel the pycolmap token when it turns True."""

    def __init__(self, cancel, token):
        self.cancel, self.token = cancel, token
        self.stop = threading.Event()

    def __enter__(self):
        if self.cancel is not None:
            def run():
                while not self.stop.wait(0.1):
                    if self.cancel():
                        self.token.cancel()
                        return
            self.thread = threading.Thread(target=run, daemon=True)
            self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        return False


class QuietColmap:
    """COLMAP's own log (glog, pages per step on stderr) down to errors while the block runs;
    our logger reports what matters."""

    def __init__(self, pycolmap):
        self.logging = getattr(pycolmap, "logging", None)

    def __enter__(self):
        if self.logging is not None:
            self.level = self.logging.minloglevel
            self.logging.minloglevel = 2
        return self

    def __exit__(self, *exc):
        if self.logging is not None:
            self.logging.minloglevel = self.level
        return False
