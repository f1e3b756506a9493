"""MJX without its notice about the optional warp backend.

``mujoco.mjx`` prints ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...``
to stdout at import when the optional ``warp`` package is absent (always, on CPU): to a user
that reads like a broken install. The first import of ``mujoco.mjx`` goes through
``quiet_mjx_import``, which drops exactly those two lines and passes any other output on.
"""

from __future__ import annotations

import contextlib
import io
import sys

_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


@contextlib.contextmanager
def quiet_mjx_import():
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            yield
    finally:
        for line in captured.getvalue().splitlines(keepends=True):
            if not line.startswith(_NOTICES):
                sys.stdout.write(line)
