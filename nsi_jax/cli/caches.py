"""The caches as the commands use them: turned on (or off, ``--no-cache``) before anything
compiles, and the warm-start hint that names the programs a command line used last time.

``simulate``, ``tune``, ``check`` and ``identify`` keep their caches (XLA executables and
serialized traced programs, see :mod:`nsi_jax.runtime.cache`) in ``$NSI_JAX_CACHE_DIR`` if set,
else ``$XDG_CACHE_HOME/nsi_jax`` (``~/.cache/nsi_jax``), so a second run with the same robot,
spec and chunk size skips both the Python tracing and the XLA compile (``identify`` keeps only
the XLA executables: its programs are traced anew).
"""

from __future__ import annotations

import argparse
from pathlib import Path

# options that change no compiled program: left out of the warm-start hint
_NOT_IN_PROGRAMS = frozenset(
    {"out", "overwrite", "no_progress", "timings", "seed", "resume", "json", "record"}
)


def default_cache_dir() -> Path:
    """The cache root (see :mod:`nsi_jax.runtime.cache`)."""
    from nsi_jax.runtime.cache import default_cache_dir as root

    return root()


def setup_compilation_cache(enabled: bool = True) -> Path | None:
    """Turn on (or off) both caches of :mod:`nsi_jax.runtime.cache`: XLA executables and serialized
    programs. Returns the cache root in use, or None."""
    from nsi_jax.runtime import cache

    if not enabled:
        cache.disable()
        return None
    return cache.enable()


def program_hint(command: str, args: argparse.Namespace) -> dict:
    """The command line as the name of its compiled programs (see :func:`warm_start`)."""
    plain = (str, int, float, bool, type(None), list, tuple)
    opts = {k: v for k, v in sorted(vars(args).items()) if isinstance(v, plain)}
    return {"command": command, **{k: v for k, v in opts.items() if k not in _NOT_IN_PROGRAMS}}


def warm_start(command: str, args: argparse.Namespace) -> dict | None:
    """Start loading, in background threads, the compiled programs that the last run of the
    same command line used (:func:`nsi_jax.runtime.prefetch.prefetch`): they load while this run
    still imports, reads its robot and samples episodes. Each program's first call checks its
    own key, so a stale hint costs some background work, never a wrong program. Call it after
    :func:`setup_compilation_cache` (the background compiles read JAX's cache too). Returns the
    hint to pass to :func:`remember_programs` at the end (None when the caches are off)."""
    from nsi_jax.runtime import cache, prefetch

    folder = cache.program_dir()
    if folder is None:
        return None
    hint = program_hint(command, args)
    prefetch.prefetch(prefetch.recall(folder, hint))
    return hint


def remember_programs(hint: dict | None) -> None:
    """Record the programs this run used under ``hint`` (from :func:`warm_start`)."""
    if hint is None:
        return
    from nsi_jax.runtime import cache, prefetch

    prefetch.remember(cache.program_dir(), hint)
