"""Warm starts that skip Python tracing: jitted programs serialized with ``jax.export``.

Tracing an episode program through MJX takes seconds of Python; JAX's persistent compilation
cache skips the XLA compile but not the trace. :class:`CachedProgram` wraps a jitted function
of pytrees: on its first call it looks for a serialized copy (``jax.export``) keyed by
everything the trace depends on, and runs that copy when found, tracing and writing it when
not. A corrupt, truncated or stale entry is detected (checksum, recorded key ingredients) and
rebuilt with a :class:`ProgramCacheWarning`; it never fails a run. An entry is data only: a
JSON header (key ingredients, input placement, PRNG key kinds, the output tree structure as
plain data) and ``jax.export``'s serialized StableHLO; nothing in it is unpickled, evaluated or
imported, and the output tree names only classes registered with
:func:`nsi_jax.runtime.tree_data.register_tree_class`.
The checksum catches damage, not a writer: whoever can write the folder chooses the programs
this process runs, so it must be writable by its user only. The deserialized program is
then compiled through JAX's persistent cache, so a warm start costs a file read and a cache
load; :func:`nsi_jax.runtime.prefetch.prefetch` does both in a background thread while the
command still imports and loads its robot (a program whose inputs are sharded over this
process's devices is compiled for the placement it was exported with).
The program run is the same with and without a cache folder: the exported StableHLO of the
same jitted function (tests check bit-identical results).

Key ingredients: the caller's (e.g. robot model digest, episode spec, controller config, chunk
size), the input shapes, dtypes, shardings and pytree structure, the device platform and
count, ``jax_enable_x64``, the jax / jaxlib / mujoco / mujoco-mjx / nsi_jax versions, and a
digest of nsi_jax's own source files (so an edited checkout never runs a stale program).

The parts: the entry files in :mod:`nsi_jax.runtime.program_file`, the output tree as data in
:mod:`nsi_jax.runtime.tree_data`, the background prefetch in :mod:`nsi_jax.runtime.prefetch`,
the key digests in :mod:`nsi_jax.runtime.digests`.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .atomic import atomic_write
from .digests import environment, tree_text
from .distributed import is_multiprocess
from .jit import program_jit as program_jit
from .prefetch import note_used, take_prefetched
from .program_file import (
    MAGIC,
    SUFFIX,
    check_outputs,
    compile_entry,
    placement,
    prune,
    read_entry,
    with_out_tree,
)
from .tree_data import tree_to_data


class ProgramCacheWarning(UserWarning):
    """A cache entry could not be used (corrupt, unreadable, unwritable); it is rebuilt."""


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_info(x) -> dict[str, Any]:
    info = {"shape": list(np.shape(x)), "dtype": str(x.dtype)}
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) > 1:
        info["sharding"] = str(sharding)
    return info


def _to_data(x):
    return jax.random.key_data(x) if _is_key(x) else x


def _from_data(x, impl: str | None):
    return x if impl is None else jax.random.wrap_key_data(x, impl=impl)


def _abstract(x) -> jax.ShapeDtypeStruct:
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) <= 1:
        sharding = None
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding)


class CachedProgram:
    """A jitted function of pytrees, run through a serialized copy kept in ``directory``.

    Args:
      fn: the jitted function (:func:`program_jit`, so that it compiles as the serialized
        copy does); its inputs and outputs are pytrees of arrays (typed PRNG keys allowed).
      name: a readable prefix of the cache file names (e.g. ``"episodes-panda"``).
      key_parts: JSON-serializable description of everything ``fn`` closes over that changes
        the traced program (the caller knows it: robot digest, spec, config, ...).
      directory: the cache folder; None runs ``fn`` itself (no serialization).

    ``last_source`` tells what the latest first call did: ``"loaded"`` (from the folder),
    ``"exported"`` (traced and written), ``"traced"`` (no folder); ``last_prefetched`` whether
    that first call found its program loaded by :func:`nsi_jax.runtime.prefetch.prefetch`.
    """

    def __init__(
        self,
        fn: Callable,
        name: str,
        key_parts: Mapping[str, Any],
        directory: str | Path | None,
    ):
        self.fn = fn
        self.name = name
        self.key_parts = json.loads(json.dumps(key_parts, sort_keys=True, default=str))
        self.directory = None if directory is None else Path(directory)
        self._compiled: dict[str, Callable] = {}
        self._traced: dict[str, dict[str, Any]] = {}  # written by trace_ahead, not compiled yet
        # one load (or trace and write) per input layout even when two threads ask at once (a
        # tuner's first step in the background and another tuner of the same problem)
        self._lock = threading.Lock()
        self.last_source: str | None = None
        self.last_prefetched = False

    # -- keys ------------------------------------------------------------------------------
    def ingredients(self, args: tuple) -> dict[str, Any]:
        leaves, treedef = jax.tree.flatten(args)
        return {
            "name": self.name,
            "caller": self.key_parts,
            "inputs": [_leaf_info(x) for x in leaves],
            "in_tree": tree_text(treedef),
            "environment": environment(),
        }

    def _keyed(self, args: tuple) -> tuple[dict[str, Any], str]:
        ingredients = self.ingredients(args)
        return ingredients, self.digest(ingredients)

    @staticmethod
    def digest(ingredients: Mapping[str, Any]) -> str:
        text = json.dumps(ingredients, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def path_for(self, digest: str) -> Path:
        assert self.directory is not None
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in self.name)
        return self.directory / f"{safe}-{digest[:32]}{SUFFIX}"

    # -- call ------------------------------------------------------------------------------
    def __call__(self, *args):
        return self.prepare(*args)(args)

    def prepare(self, *args) -> Callable[[tuple], Any]:
        """The program for arguments shaped and placed like ``args``, loaded (or traced and
        written) and compiled now, as ``run(args)``: with several processes each compiles at
        its own pace before a barrier, and all then run together
        (:func:`nsi_jax.runtime.distributed.run_together`). Without a folder: ``fn`` compiled
        here."""
        if self.directory is None:
            self.last_source = "traced"
            if not is_multiprocess():
                return lambda call_args: self.fn(*call_args)
            leaves, treedef = jax.tree.flatten(args)
            sig = str((treedef, [(x.shape, str(x.dtype), str(x.sharding)) for x in leaves]))
            run = self._compiled.get(sig)
            if run is None:  # compiled once per argument layout, not once per call
                compiled = self.fn.lower(*args).compile()
                run = self._compiled[sig] = lambda call_args: compiled(*call_args)
            return run
        ingredients, digest = self._keyed(args)
        with self._lock:
            run = self._compiled.get(digest)
            if run is None:
                run = self._load_or_export(args, ingredients, digest)
                self._compiled[digest] = run
        return run

    def trace_ahead(self, *args) -> None:
        """Trace and write the program for arguments like ``args`` now, without compiling it,
        when it has to be traced (no entry in the folder, none traced yet); the next call
        compiles what this traced. Tracing is Python and holds the interpreter lock, compiling
        does not: a caller that compiles this program on another thread while it prepares a
        second program traces this one first, so that the two traces do not share the lock
        (the tuner's first step: its gradient's trace took 32.5 s beside the held-out
        program's 10.9 s one; traced first, step 1 came 5-9 % sooner in a cold main job).
        Without a folder: nothing (the call traces, as before)."""
        if self.directory is None:
            return
        ingredients, digest = self._keyed(args)
        with self._lock:
            path = self.path_for(digest)
            if digest in self._compiled or digest in self._traced or path.exists():
                return
            entry = self._export(args)
            self._write(path, ingredients, entry)
            self._traced[digest] = entry

    def _load_or_export(self, args, ingredients, digest) -> Callable:
        path = self.path_for(digest)
        avals = [_abstract(_to_data(x)) for x in jax.tree.leaves(args)]
        traced = self._traced.pop(digest, None)
        loaded = None if traced is not None else self._load(path, ingredients, avals)
        self.last_source = "exported" if loaded is None else "loaded"
        if traced is not None:
            loaded = traced, compile_entry(traced, avals)
        elif loaded is None:
            entry = self._export(args)
            self._write(path, ingredients, entry)
            loaded = entry, compile_entry(entry, avals)
        entry, compiled = loaded
        note_used(path, self)
        in_impls, out_impls = entry["in_key_impls"], entry["out_key_impls"]
        out_tree = entry["out_tree"]
        # one process: each input moved to where the program takes it, committed or not (one
        # compiled executable; with several devices a replicated input, e.g. gains a jitted
        # function committed to device 0, is copied to every device; one in place is not)
        placed = None if is_multiprocess() else list(compiled.input_shardings[0])
        name = self.name  # not self: run is kept in self._compiled (no reference cycle)

        def run(call_args):
            leaves = [_to_data(x) for x in jax.tree.leaves(call_args)]
            if len(leaves) != len(in_impls):
                raise ValueError(f"{name}: program called with a different input structure")
            if placed is not None:
                leaves = jax.device_put(leaves, placed)
            outs = compiled(*leaves)
            outs = [_from_data(x, impl) for x, impl in zip(outs, out_impls, strict=True)]
            return jax.tree.unflatten(out_tree, outs)

        return run

    def _load(self, path: Path, ingredients: Mapping[str, Any], avals):
        """(entry, compiled) of the entry at ``path`` (prefetched or read now) if it exists and
        is usable for inputs ``avals``; None otherwise, with a warning for an unusable one."""
        entry, compiled = take_prefetched(path, ingredients)
        self.last_prefetched = compiled is not None
        if entry is None and not path.exists():
            return None
        try:
            if entry is None:
                header, entry = read_entry(path)
                if header["ingredients"] != json.loads(json.dumps(ingredients, default=str)):
                    raise ValueError("recorded key ingredients differ")
            entry = with_out_tree(entry, len(avals))
            if compiled is None:
                compiled = compile_entry(entry, avals)
            check_outputs(compiled, entry)
            os.utime(path)  # recently used: kept by the pruning
            return entry, compiled
        except Exception as e:  # any unusable entry is rebuilt, never fatal
            self.last_prefetched = False
            warnings.warn(
                f"nsi_jax program cache: {path.name} unusable ({_short(e)}); rebuilding it",
                ProgramCacheWarning,
                stacklevel=4,
            )
            return None

    def _export(self, args) -> dict[str, Any]:
        leaves, in_tree = jax.tree.flatten(args)
        in_impls = [str(jax.random.key_impl(x)) if _is_key(x) else None for x in leaves]
        captured: dict[str, Any] = {}
        # traced inside the export's own jit: the function under a program_jit (options may
        # only sit on the outermost jit; the export's copy compiles with them in compile_entry)
        fn = getattr(self.fn, "__wrapped__", self.fn)

        def flat_fn(*data):
            call_args = jax.tree.unflatten(
                in_tree, [_from_data(x, impl) for x, impl in zip(data, in_impls, strict=True)]
            )
            out = fn(*call_args)
            out_leaves, out_tree = jax.tree.flatten(out)
            captured["out_tree"] = out_tree
            captured["out_key_impls"] = [
                str(jax.random.key_impl(x)) if _is_key(x) else None for x in out_leaves
            ]
            return [_to_data(x) for x in out_leaves]

        avals = [_abstract(_to_data(x)) for x in leaves]
        exported = jax.export.export(jax.jit(flat_fn))(*avals)
        return {
            "serialized": bytes(exported.serialize()),
            "placement": placement(avals),
            "in_key_impls": in_impls,
            "out_key_impls": captured["out_key_impls"],
            "out_tree": captured["out_tree"],
        }

    # -- files -----------------------------------------------------------------------------
    def _write(self, path: Path, ingredients: Mapping[str, Any], entry: Mapping) -> None:
        body = entry["serialized"]
        try:
            header = json.dumps(
                {
                    "ingredients": ingredients,
                    "body_bytes": len(body),
                    "body_sha256": hashlib.sha256(body).hexdigest(),
                    "created_unix_s": time.time(),
                    "program": {
                        "placement": entry["placement"],
                        "in_key_impls": entry["in_key_impls"],
                        "out_key_impls": entry["out_key_impls"],
                        "out_tree": tree_to_data(entry["out_tree"]),
                    },
                },
                default=str,
            ).encode()
            path.parent.mkdir(parents=True, exist_ok=True)
            data = MAGIC + len(header).to_bytes(8, "little") + header + body
            atomic_write(path, lambda f: f.write(data), durable=False, private=True)
            prune(path.parent)
        except (OSError, ValueError) as e:
            reason = e.strerror if isinstance(e, OSError) and e.strerror else e
            warnings.warn(
                f"nsi_jax program cache: cannot write {path} ({reason}); "
                "the next run will trace again",
                ProgramCacheWarning,
                stacklevel=4,
            )


def _short(e: Exception, limit: int = 200) -> str:
    """An exception as one short line (a deserializer's message can be long)."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
