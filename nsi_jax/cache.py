"""Where nsi_jax keeps what it compiles: one cache folder with two parts.

``<root>/xla``: JAX's persistent compilation cache (XLA executables, keyed by JAX from the
program text, so a second run skips the XLA compile). ``<root>/programs``: serialized traced
programs (:mod:`nsi_jax.program_cache`, keyed by everything the trace depends on, so a second
run also skips the Python tracing). ``<root>`` is ``$NSI_JAX_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/nsi_jax``, else ``~/.cache/nsi_jax``.

The CLI calls :func:`enable` itself (``--no-cache`` turns it off); from Python, call
``nsi_jax.cache.enable()`` once, before the first compile, to get the same warm starts.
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


def enable(root: str | Path | None = None) -> Path | None:
    """Turn on both caches under ``root`` (default :func:`default_cache_dir`).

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
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(root / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    _state["root"] = root
    return root


def disable() -> None:
    """Turn off the program cache and JAX's persistent compilation cache."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    _state["root"] = None


def program_dir() -> Path | None:
    """The serialized-program folder in use, or None when caching is off."""
    root = _state["root"]
    return None if root is None else root / "programs"
