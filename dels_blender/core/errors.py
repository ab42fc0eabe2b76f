"""User-facing errors: one clear line, no traceback needed to understand them."""


class DelsError(Exception):
    """Bad input or an unrecoverable condition the user can fix (message is one line)."""


class Cancelled(Exception):
    """Raised inside the pipeline when the caller's cancel callback returns True."""
