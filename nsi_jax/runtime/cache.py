"""Where nsi_jax keeps what it compiles: one cache folder with two parts.

``<root>/xla``: JAX's persistent compilation cache (XLA executables, keyed by JAX from the
program text, so a second run skips the XLA compile). ``<root>/programs``: serialized traced
programs (:mod:`nsi_jax.runtime.program_cache`, keyed by everything the trace depends on, so
a second run also skips the Python tracing). ``<root>`` is ``$NSI_JAX_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/nsi_jax``, else ``~/.cache/nsi_jax``.

The CLI calls :func:`enable` itself (``--no-cache`` turns it off); from Python, call
``nsi_jax.runtime.cache.enable()`` once to get the same warm starts (best before the first
compile; a later call still takes effect for what compiles after it).
Deleting the folder is always safe.

Both parts decide what runs in this process (``xla/`` holds native code), so only their user
should be able to write them: new folders are made with mode 0700, and :func:`enable` warns
(:class:`CacheFolderWarning`) when a folder is writable by its group or others or owned by
another user.
"""

from __future__ import annotations

import os
import stat
import sys
import warnings
from pathlib import Path

CACHE_ENV = "NSI_JAX_CACHE_DIR"

# Programs that compile faster than this are not written to the XLA cache (JAX's own default
# is 1 s, which would leave the episode sampler out of it).
MIN_COMPILE_TIME_S = 0.1

# XLA's own caches that JAX turns on beside its persistent cache (its default: the GPU
# autotuning cache): "none" of them, so that the cache keys do not depend on the folder's
# path (see :func:`enable`).
XLA_EXTRA_CACHES = "none"

_state: dict[str, Path | None] = {"root": None}


class CacheFolderWarning(UserWarning):
    """A cache folder that someone other than its user can write (or that another user owns)."""


def default_cache_dir() -> Path:
    """``$NSI_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/nsi_jax``, else ``~/.cache/nsi_jax``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "nsi_jax"


def enable(root: str | Path | None = None, programs: bool = True) -> Path | None:
    """Turn on both caches under ``root`` (default :func:`default_cache_dir`); with
    ``programs=False`` only JAX's (XLA executables), not the serialized programs.

    Returns the root in use, or None when the folder cannot be created (the run then goes on
    without caches and says so on stderr).
    """
    import jax

    root = default_cache_dir() if root is None else Path(root).expanduser()
    folders = (root, root / "xla", root / "programs")
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        for folder in folders:  # new ones private to this user (parents keep the default)
            folder.mkdir(mode=0o700, exist_ok=True)
    except OSError as e:
        print(f"nsi-jax: note: caches off ({root}: {e.strerror or e})", file=sys.stderr)
        disable()
        return None
    warn_if_shared(folders)
    _set_xla_cache(True, root / "xla")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    # JAX's default also turns on XLA's GPU autotuning cache, a folder inside the cache
    # folder whose path then enters every executable's cache key: a cache folder copied or
    # moved elsewhere (a CI cache, a container image, a renamed home) would miss on every
    # program. Off, the keys do not depend on where the folder is.
    jax.config.update("jax_persistent_cache_enable_xla_caches", XLA_EXTRA_CACHES)
    _state["root"] = root if programs else None
    return root


def shared_folders(folders) -> list[Path]:
    """Those of ``folders`` that a user other than this process's can write: group- or
    world-writable (a sticky bit does not help: others can still add entries), or owned by
    another user."""
    uid = os.getuid() if hasattr(os, "getuid") else None
    shared = []
    for folder in map(Path, folders):
        try:
            st = folder.stat()
        except OSError:
            continue
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) or (uid is not None and st.st_uid != uid):
            shared.append(folder)
    return shared


def warn_if_shared(folders) -> None:
    """One :class:`CacheFolderWarning` naming the ``folders`` others can write, and the fix."""
    shared = shared_folders(folders)
    if shared:
        names = " ".join(str(f) for f in shared)
        warnings.warn(
            f"nsi_jax cache folder {names} can be written by other users, who could then choose "
            f"the programs this process runs; fix: chmod go-w {names} (and own it), or set "
            f"{CACHE_ENV} to a folder of your own",
            CacheFolderWarning,
            stacklevel=3,
        )


def _set_xla_cache(on: bool, folder: Path | None = None) -> None:
    """Point JAX's persistent cache at ``folder`` (or turn it off). JAX reads these settings
    once, at the first compile of the process; when they change after that, its cache is reset
    so the change takes effect (otherwise executables would silently go to the old folder, or
    nowhere)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
    jax.config.update("jax_enable_compilation_cache", on)
    if folder is not None:
        jax.config.update("jax_compilation_cache_dir", str(folder))
    if (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir) != before:
        compilation_cache.reset_cache()


def disable() -> None:
    """Turn off the program cache and JAX's persistent compilation cache."""
    _set_xla_cache(False)
    _state["root"] = None


def program_dir() -> Path | None:
    """The serialized-program folder in use, or None when caching is off."""
    root = _state["root"]
    return None if root is None else root / "programs"
