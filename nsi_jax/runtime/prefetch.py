"""Warm starts in the background: prefetch threads and the hints that name what to prefetch.

:func:`prefetch` reads entries of the program cache and compiles them in background threads
(XLA releases the GIL while it loads an executable) while a command still imports and loads its
robot; :func:`remember` / :func:`recall` record under a key (e.g. a command line) which entries
a run used, so that the next run with that key can prefetch them before it can compute their
keys. Nothing prefetched is trusted: the first call of a program compares the entry's recorded
key ingredients with its own (:func:`take_prefetched`).
"""

from __future__ import annotations

import atexit
import hashlib
import json
import threading
import time
import weakref
from collections.abc import Mapping
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from .atomic import write_text
from .program_file import MAX_ENTRIES, SUFFIX, compile_entry, prune, read_entry

_USED: list[Path] = []  # entries this process loaded or wrote, in order
# entries a live program of this process holds loaded (weak values: the programs): not
# prefetched again, a copy nobody would take (a gradient program is about 1 GB resident)
_HELD: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_PREFETCHED: dict[Path, Future] = {}
_HINTS = "hints"


def used_entries() -> list[Path]:
    """The program entries this process has run so far (each once, in first-use order)."""
    return list(dict.fromkeys(_USED))


def prefetch(paths) -> None:
    """Read the entries at ``paths`` and compile them (from JAX's persistent cache, when warm)
    in background threads, so that a later first call of the program they hold finds it
    ready. Nothing is trusted here: that call still compares the entry's recorded key
    ingredients with its own and ignores a prefetched entry that differs. Missing files are
    skipped."""
    for p in paths:
        p = Path(p)
        if p in _PREFETCHED or p in _HELD or not p.is_file():
            continue
        fut: Future = Future()
        _PREFETCHED[p] = fut

        def work(p=p, fut=fut):
            try:
                header, entry = read_entry(p)
                fut.set_result((header["ingredients"], entry, compile_entry(entry)))
            except Exception as e:  # the first call reads the file itself and reports it
                fut.set_exception(e)

        t = threading.Thread(target=work, name=f"{PREFETCH_THREAD}-{p.name}", daemon=True)
        if not _THREADS:
            atexit.register(join_prefetch_threads)
        _THREADS.append(t)
        t.start()


PREFETCH_THREAD = "nsi_jax-prefetch"
_THREADS: list[threading.Thread] = []


def join_prefetch_threads(timeout_s: float = 120.0) -> None:
    """At exit, wait for prefetches still compiling. A daemon thread inside XLA when the
    interpreter shuts down aborts the process ("terminate called ...", exit 134), e.g. after
    Ctrl-C or an error in the first seconds of a run that prefetched its programs."""
    deadline = time.monotonic() + timeout_s
    for t in _THREADS:
        t.join(max(0.0, deadline - time.monotonic()))


def take_prefetched(path: Path, ingredients: Mapping[str, Any]):
    """(entry, compiled) of a prefetched ``path`` whose recorded ingredients equal
    ``ingredients``; (None, None) otherwise."""
    fut = _PREFETCHED.pop(path, None)
    if fut is None:
        return None, None
    try:
        recorded, entry, compiled = fut.result()
    except Exception:
        return None, None
    if recorded != json.loads(json.dumps(ingredients, default=str)):
        return None, None
    return entry, compiled


def _hint_path(directory: Path, hint_key: Mapping[str, Any]) -> Path:
    text = json.dumps(hint_key, sort_keys=True, default=str)
    return Path(directory) / _HINTS / f"{hashlib.sha256(text.encode()).hexdigest()[:32]}.json"


def remember(directory: str | Path | None, hint_key: Mapping[str, Any]) -> None:
    """Record which entries this process used, under ``hint_key`` (e.g. a command line), so
    that the next run with the same key can :func:`prefetch` them before it can compute their
    keys. Best effort: a hint that cannot be written is skipped."""
    if directory is None:
        return
    used = [p for p in used_entries() if p.parent == Path(directory)]
    if not used:
        return
    path = _hint_path(Path(directory), hint_key)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, json.dumps([p.name for p in used]), durable=False, private=True)
        prune(path.parent, keep=4 * MAX_ENTRIES, suffix=".json")
    except OSError:
        pass


def recall(directory: str | Path | None, hint_key: Mapping[str, Any]) -> list[Path]:
    """The entries a previous run with ``hint_key`` used ([] if none is recorded)."""
    if directory is None:
        return []
    try:
        names = json.loads(_hint_path(Path(directory), hint_key).read_text())
        # entries of this folder only (a note naming a path elsewhere is skipped)
        names = [str(n) for n in names]
        return [Path(directory) / n for n in names if n.endswith(SUFFIX) and Path(n).name == n]
    except (OSError, ValueError, TypeError):
        return []


def note_used(path: Path, holder: Any = None) -> None:
    """Record that this process ran the entry at ``path`` (see :func:`used_entries`), loaded
    in ``holder`` (a program object: while it lives, :func:`prefetch` skips the entry)."""
    _USED.append(path)
    if holder is not None:
        _HELD[path] = holder
