"""Atomic file writes: the one way nsi_jax writes a file.

The content goes to a temporary file in the destination's folder, which then takes the
destination's name in one step (``os.replace``; ``os.link`` where an existing file must not be
replaced), so a reader sees the old file or the new one, never a part, and a failed write leaves
nothing behind.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(
    path: str | Path,
    write: Callable[[io.BufferedWriter], None],
    *,
    overwrite: bool = True,
    durable: bool = True,
    private: bool = False,
) -> Path:
    """Call ``write(binary file)`` on a temporary file next to ``path``, then give it ``path``'s
    name; returns ``path``.

    Args:
      overwrite: replace an existing ``path``; if False the final step is ``os.link``, which
        fails with ``FileExistsError`` if ``path`` exists (or appeared meanwhile: not even a
        concurrent writer's file is replaced).
      durable: ``fsync`` the content before the rename (off for caches that are rebuilt).
      private: keep ``mkstemp``'s mode 0600 instead of the usual 0666 less the umask.
    """
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        if not private:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; use the usual mode
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, p)
            return p
        try:
            os.link(tmp, p)
        except FileExistsError:
            raise
        except OSError:  # file system without hard links: best effort
            if p.exists():
                raise FileExistsError(p) from None
            os.replace(tmp, p)
            return p
        os.unlink(tmp)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def write_text(path: str | Path, text: str, overwrite: bool = True, **options) -> Path:
    """:func:`atomic_write` of ``text`` as UTF-8."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda f: f.write(data), overwrite=overwrite, **options)
