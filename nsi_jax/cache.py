"""Where nsi_jax keeps what it compiles: one cache folder with two parts.

``<root>/xla``: JAX's persistent compilation cache (XLA executables, keyed by JAX from the
program text, so a second run skips the XLA compile). ``<root>/programs``: serialized traced
programs (:mod:`nsi_jax.program_cache`, keyed by everything the trace depends on, so a second
run also skips the Python tracing). ``<root>`` is ``$NSI_JAX_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/nsi_jax``, else ``~/.cache/nsi_jax``.

The CLI calls :func:`enable` itself (``--no-cache`` turns it off); from Python, call
``nsi_jax.cache.enable()`` once to get the same warm starts (best before the first compile; a
later call still takes effect for what compiles after it).
Deleting the folder is always safe.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

CACHE_ENV = "NSI_JAX_CACHE_DIR"

# Programs that compile faster than this are not written to the XLA cache (JAX's own default
# is 1 s, which would leave the episode sampler out of it).
MIN_COMPILE_TIME_S = 0.1

_state: dict[str, Path | None] = {"root": None}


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
    try:
        (root / "xla").mkdir(parents=True, exist_ok=True)
        (root / "programs").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"nsi-jax: note: caches off ({root}: {e.strerror or e})", file=sys.stderr)
        disable()
        return None
    _set_xla_cache(True, root / "xla")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    _state["root"] = root if programs else None
    return root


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
