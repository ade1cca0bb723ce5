"""``mujoco.mjx``, imported without the lines it prints when its optional Warp backend is not installed.

mujoco-mjx prints ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...`` to stdout on
import where NVIDIA Warp is absent; this package never uses that backend (``impl="jax"`` throughout), so
every command would start with two lines that look like an error. Anything else the import prints is
passed through unchanged.
"""

from __future__ import annotations

import contextlib
import io
import sys

_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")

with contextlib.redirect_stdout(io.StringIO()) as _printed:
    from mujoco import mjx
for _line in _printed.getvalue().splitlines(keepends=True):
    if not _line.startswith(_WARP_LINES):
        sys.stdout.write(_line)

__all__ = ["mjx"]
