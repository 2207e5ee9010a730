"""Import ``mujoco.mjx`` without the "Failed to import warp" lines it prints to stdout.

The optional Warp backend is absent on CPU installs; mujoco-mjx 3.17 reports that with two
``print`` calls at import. Those two lines are swallowed here; anything else printed is passed on.
"""

from __future__ import annotations

import contextlib
import io
import sys

_buf = io.StringIO()
with contextlib.redirect_stdout(_buf):
    from mujoco import mjx as mjx

for _line in _buf.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line, file=sys.stdout)
del _buf

# cheaper derivatives for MJX's scalar-indexed math helpers, same values (see _mjx_autodiff)
from . import _mjx_autodiff  # noqa: E402

_mjx_autodiff.install()
