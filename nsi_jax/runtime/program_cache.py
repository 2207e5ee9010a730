"""Warm starts that skip Python tracing: jitted programs serialized with ``jax.export``.

Tracing an episode program through MJX takes seconds of Python; JAX's persistent compilation
cache skips the XLA compile but not the trace. :class:`CachedProgram` wraps a jitted function
of pytrees: on its first call it looks for a serialized copy (``jax.export``) keyed by
everything the trace depends on, and runs that copy when found, tracing and writing it when
not. A corrupt, truncated or stale entry is detected (checksum, recorded key ingredients) and
rebuilt with a :class:`ProgramCacheWarning`; it never fails a run. An entry is data only: a
JSON header (key ingredients, input placement, PRNG key kinds, the output tree structure as
plain data) and ``jax.export``'s serialized StableHLO; nothing in it is unpickled, evaluated or
imported, and the output tree names only classes registered here (:func:`register_tree_class`).
The checksum catches damage, not a writer: whoever can write the folder chooses the programs
this process runs, so it must be writable by its user only. The deserialized program is
then compiled through JAX's persistent cache, so a warm start costs a file read and a cache
load; :func:`prefetch` does both in a background thread (XLA releases the GIL while it loads
an executable) while the command still imports and loads its robot, with :func:`remember` /
:func:`recall` naming the entries a command line used last time (a program whose inputs are
sharded over this process's devices is compiled for the placement it was exported with).
The program run is the same with and without a cache folder: the exported StableHLO of the
same jitted function (tests check bit-identical results).

Key ingredients: the caller's (e.g. robot model digest, episode spec, controller config, chunk
size), the input shapes, dtypes, shardings and pytree structure, the device platform and
count, ``jax_enable_x64``, the jax / jaxlib / mujoco / mujoco-mjx / nsi_jax versions, and a
digest of nsi_jax's own source files (so an edited checkout never runs a stale program).
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import hashlib
import json
import os
import re
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .atomic import atomic_write, write_text
from .distributed import is_multiprocess
from .jit import COMPILER_OPTIONS as COMPILER_OPTIONS
from .jit import program_jit as program_jit

MAGIC = b"NSIPROG2\n"  # 2: JSON header + serialized jax.export bytes (1 was a pickle)
SUFFIX = ".nsiprog"
MAX_ENTRIES = 64  # oldest entries beyond this are deleted when a new one is written


class ProgramCacheWarning(UserWarning):
    """A cache entry could not be used (corrupt, unreadable, unwritable); it is rebuilt."""


def source_digest() -> str:
    """sha256 of nsi_jax's traced source files, as they were when this module was imported
    (an edit made while a process runs cannot give its old code a new key)."""
    return _SOURCE_DIGEST


def package_digest(pkg: Path, skip_names: tuple[str, ...] = (), skip_dirs=()) -> str:
    """sha256 of a package folder's Python files (names and contents), minus the files named
    in ``skip_names`` and the sub-folders in ``skip_dirs``."""
    h = hashlib.sha256()
    for p in sorted(Path(pkg).rglob("*.py")):
        rel = p.relative_to(pkg)
        if p.name in skip_names or any(part in skip_dirs for part in rel.parts):
            continue
        h.update(str(rel).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _source_digest_now() -> str:
    """sha256 of nsi_jax's Python source files (names and contents), except those that no
    traced program runs: the command line (``cli/``), the benchmarks (``benchmarks/``) and the
    reports (``report.py``)."""
    pkg = Path(__file__).resolve().parents[1]  # nsi_jax/
    return package_digest(pkg, skip_names=("report.py",), skip_dirs=("cli", "benchmarks"))


_SOURCE_DIGEST = _source_digest_now()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def environment() -> dict[str, Any]:
    """The ingredients of every key that do not come from the caller."""
    return {
        **_static_environment(),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "compiler_options": COMPILER_OPTIONS,
    }


@functools.lru_cache(maxsize=1)
def _static_environment() -> dict[str, Any]:
    """What cannot change within a process (looked up once, not at every call)."""
    from .. import __version__

    devices = jax.devices()
    return {
        "nsi_jax": __version__,
        "nsi_jax_source": source_digest(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"),
        "platform": devices[0].platform,
        "device_count": len(devices),
    }


def _tree_text(treedef) -> str:
    """``str(treedef)`` without memory addresses (static numpy fields of an ``mjx.Model`` print
    as wrapper objects; their contents are covered by the model digest)."""
    return re.sub(r" object at 0x[0-9a-fA-F]+", "", str(treedef))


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


# -- tree structures as plain data --------------------------------------------------------------
# An output tree is stored as nested [kind, aux, children] lists ("*" for a leaf): kind is
# "tuple", "list", "dict", "None" or the name of a class registered with register_tree_class;
# aux is the node's static data (dict keys, a dataclass's static fields) as JSON values, tuples
# written {"tuple": [...]}. Reading one resolves kinds through that registry only, and checks
# each node's arity against its class before jax builds it (a custom node with missing
# children crashes jaxlib's unflatten).

# registered name -> (class, number of children, number of static fields or None: no aux)
_TREE_CLASSES: dict[str, tuple[type, int, int | None]] = {}
_BUILTIN_NODES: dict[str, type] = {"tuple": tuple, "list": list, "dict": dict, "None": type(None)}
_BUILTIN_KINDS = {cls: kind for kind, cls in _BUILTIN_NODES.items()}
_LEAF = "*"
_LEAF_DEF = jax.tree.structure(0)


def _class_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_tree_class(cls: type) -> type:
    """Allow ``cls`` in the output tree of a stored program: a NamedTuple, or a dataclass
    registered with ``jax.tree_util.register_dataclass`` (static fields marked
    ``metadata={"static": True}``, holding plain data: strings, numbers, tuples). Returns
    ``cls``, so it can decorate the class. A program whose outputs hold an unregistered class
    still runs, but is not written (a :class:`ProgramCacheWarning` names the class)."""
    if isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields"):
        arity: tuple[int, int | None] = (len(cls._fields), None)
    elif isinstance(cls, type) and dataclasses.is_dataclass(cls):
        static = [bool(f.metadata.get("static", False)) for f in dataclasses.fields(cls)]
        arity = (static.count(False), static.count(True))
    else:
        raise TypeError(f"register_tree_class takes a NamedTuple or a dataclass, not {cls!r}")
    _TREE_CLASSES[_class_name(cls)] = (cls, *arity)
    return cls


def _check_arity(kind: str, aux, n_children: int) -> None:
    """ValueError unless a node of ``kind`` with static data ``aux`` may have ``n_children``."""
    if kind == "dict":
        if not (isinstance(aux, list) and len(aux) == n_children == len(set(map(repr, aux)))):
            raise ValueError("dict keys do not match its entries")
    elif kind in ("tuple", "list", "None"):
        if aux is not None or (kind == "None" and n_children):
            raise ValueError(f"{kind} node with static data or children")
    else:
        _, n, n_aux = _TREE_CLASSES[kind]
        ok = aux is None if n_aux is None else isinstance(aux, tuple) and len(aux) == n_aux
        if not ok or n != n_children:
            raise ValueError(f"{kind} node does not match its fields")


def _aux_to_data(x):
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, (tuple, list)):
        items = [_aux_to_data(v) for v in x]
        return {"tuple": items} if isinstance(x, tuple) else items
    raise ValueError(f"static tree data of type {type(x).__name__} is not plain data")


def _aux_from_data(x):
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, list):
        return [_aux_from_data(v) for v in x]
    if isinstance(x, dict) and list(x) == ["tuple"] and isinstance(x["tuple"], list):
        return tuple(_aux_from_data(v) for v in x["tuple"])
    raise ValueError("malformed static tree data")


def tree_to_data(treedef) -> Any:
    """``treedef`` as JSON-serializable data; ValueError for a class not registered with
    :func:`register_tree_class` or static data that is not plain."""
    node = treedef.node_data()
    if node is None:
        return _LEAF
    cls, aux = node
    kind = _BUILTIN_KINDS.get(cls)
    if kind is None:
        kind = _class_name(cls)
        if _TREE_CLASSES.get(kind, (None,))[0] is not cls:
            raise ValueError(f"output class {kind} is not registered (register_tree_class)")
    children = treedef.children()
    _check_arity(kind, aux, len(children))  # written only if it will read back
    return [kind, _aux_to_data(aux), [tree_to_data(c) for c in children]]


def tree_from_data(data) -> Any:
    """The treedef that :func:`tree_to_data` wrote; ValueError for anything else (an unknown
    kind, a node whose static data does not fit its children)."""
    treedef = _node_from_data(data)
    # the registered classes build it and flatten back to it (no stray or missing children)
    if jax.tree.structure(treedef.unflatten([0] * treedef.num_leaves)) != treedef:
        raise ValueError("tree structure does not rebuild itself")
    return treedef


def _node_from_data(data):
    if data == _LEAF:
        return _LEAF_DEF
    if not (isinstance(data, list) and len(data) == 3 and isinstance(data[0], str)):
        raise ValueError("malformed tree structure")
    kind, aux, children = data[0], _aux_from_data(data[1]), data[2]
    if kind in _BUILTIN_NODES:
        cls = _BUILTIN_NODES[kind]
    elif kind in _TREE_CLASSES:
        cls = _TREE_CLASSES[kind][0]
    else:
        raise ValueError(f"tree node {kind[:80]!r} is not a registered class")
    if not isinstance(children, list):
        raise ValueError("malformed tree structure")
    _check_arity(kind, aux, len(children))
    nodes = [_node_from_data(c) for c in children]
    return _LEAF_DEF.from_node_data_and_children(jax.tree_util.default_registry, (cls, aux), nodes)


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
    that first call found its program loaded by :func:`prefetch`.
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
        self.last_source: str | None = None
        self.last_prefetched = False

    # -- keys ------------------------------------------------------------------------------
    def ingredients(self, args: tuple) -> dict[str, Any]:
        leaves, treedef = jax.tree.flatten(args)
        return {
            "name": self.name,
            "caller": self.key_parts,
            "inputs": [_leaf_info(x) for x in leaves],
            "in_tree": _tree_text(treedef),
            "environment": environment(),
        }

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
        ingredients = self.ingredients(args)
        digest = self.digest(ingredients)
        run = self._compiled.get(digest)
        if run is None:
            run = self._load_or_export(args, ingredients, digest)
            self._compiled[digest] = run
        return run

    def _load_or_export(self, args, ingredients, digest) -> Callable:
        path = self.path_for(digest)
        avals = [_abstract(_to_data(x)) for x in jax.tree.leaves(args)]
        loaded = self._load(path, ingredients, avals)
        self.last_source = "exported" if loaded is None else "loaded"
        if loaded is None:
            entry = self._export(args)
            self._write(path, ingredients, entry)
            loaded = entry, _compile(entry, avals)
        entry, compiled = loaded
        _USED.append(path)
        in_impls, out_impls = entry["in_key_impls"], entry["out_key_impls"]
        out_tree = entry["out_tree"]
        # one process: each input moved to where the program takes it, committed or not (one
        # compiled executable; with several devices a replicated input, e.g. gains a jitted
        # function committed to device 0, is copied to every device; one in place is not)
        placed = None if is_multiprocess() else list(compiled.input_shardings[0])

        def run(call_args):
            leaves = [_to_data(x) for x in jax.tree.leaves(call_args)]
            if len(leaves) != len(in_impls):
                raise ValueError(f"{self.name}: program called with a different input structure")
            if placed is not None:
                leaves = jax.device_put(leaves, placed)
            outs = compiled(*leaves)
            outs = [_from_data(x, impl) for x, impl in zip(outs, out_impls, strict=True)]
            return jax.tree.unflatten(out_tree, outs)

        return run

    def _load(self, path: Path, ingredients: Mapping[str, Any], avals):
        """(entry, compiled) of the entry at ``path`` (prefetched or read now) if it exists and
        is usable for inputs ``avals``; None otherwise, with a warning for an unusable one."""
        entry, compiled = _take_prefetched(path, ingredients)
        self.last_prefetched = compiled is not None
        if entry is None and not path.exists():
            return None
        try:
            if entry is None:
                header, entry = _read_entry(path)
                if header["ingredients"] != json.loads(json.dumps(ingredients, default=str)):
                    raise ValueError("recorded key ingredients differ")
            entry = _with_out_tree(entry, len(avals))
            if compiled is None:
                compiled = _compile(entry, avals)
            _check_outputs(compiled, entry)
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
        # only sit on the outermost jit; the export's copy compiles with them in _compile)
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
            "placement": _placement(avals),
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
            _prune(path.parent)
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


def _read_entry(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(header, entry) of the file at ``path``, the entry's output tree still as data (see
    :func:`_with_out_tree`); raises ValueError if it is not a complete, intact, well-formed
    entry (wrong magic, truncated, checksum, a field of the wrong type)."""
    raw = path.read_bytes()
    if not raw.startswith(MAGIC):
        raise ValueError("not an nsi_jax program file")
    pos = len(MAGIC)
    header_len = int.from_bytes(raw[pos : pos + 8], "little")
    header = json.loads(raw[pos + 8 : pos + 8 + header_len])
    body = raw[pos + 8 + header_len :]
    if not isinstance(header, dict) or not isinstance(header.get("program"), dict):
        raise ValueError("malformed header")
    if len(body) != header.get("body_bytes"):
        raise ValueError(f"truncated ({len(body)} of {header.get('body_bytes')} bytes)")
    if hashlib.sha256(body).hexdigest() != header.get("body_sha256"):
        raise ValueError("checksum mismatch")
    program = header["program"]
    entry = {
        "serialized": body,
        "placement": _placement_from_data(program.get("placement")),
        "in_key_impls": _key_impls(program.get("in_key_impls")),
        "out_key_impls": _key_impls(program.get("out_key_impls")),
        "out_tree_data": program.get("out_tree"),
    }
    return header, entry


def _with_out_tree(entry: Mapping[str, Any], n_inputs: int) -> dict[str, Any]:
    """A read entry with its output tree rebuilt (through the registered classes: called where
    the program runs, after its modules are imported), checked against its own counts."""
    if "out_tree" in entry:
        return dict(entry)
    out_tree = tree_from_data(entry["out_tree_data"])
    if len(entry["in_key_impls"]) != n_inputs:
        raise ValueError(f"{len(entry['in_key_impls'])} inputs recorded, called with {n_inputs}")
    if out_tree.num_leaves != len(entry["out_key_impls"]):
        raise ValueError("output tree and outputs differ in length")
    return {**entry, "out_tree": out_tree}


def _check_outputs(compiled, entry: Mapping[str, Any]) -> None:
    """ValueError unless the compiled program's outputs are what the header says they are (as
    many, PRNG key data of the recorded kind where it records one), so the calls cannot fail."""
    outs = jax.tree.leaves(compiled.out_info)
    if len(outs) != len(entry["out_key_impls"]):
        raise ValueError(f"{len(outs)} outputs, {len(entry['out_key_impls'])} recorded")
    for out, impl in zip(outs, entry["out_key_impls"], strict=True):
        if impl is not None:
            wrap = functools.partial(jax.random.wrap_key_data, impl=impl)
            jax.eval_shape(wrap, jax.ShapeDtypeStruct(out.shape, out.dtype))


def _key_impls(data) -> list[str | None]:
    if not isinstance(data, list) or not all(x is None or isinstance(x, str) for x in data):
        raise ValueError("malformed PRNG key kinds")
    return data


def _placement_from_data(data) -> dict[str, Any] | None:
    """A placement as :func:`_placement` made it, from its JSON form (lists back to tuples)."""
    if data is None:
        return None

    def axes(x):
        if x is None or isinstance(x, str):
            return x
        if isinstance(x, list) and all(isinstance(a, str) for a in x):
            return tuple(x)
        raise ValueError("malformed partition spec")

    try:
        names, sizes, specs = data["axis_names"], data["axis_sizes"], data["specs"]
        ok = all(isinstance(n, str) for n in names) and all(
            isinstance(k, int) and k > 0 for k in sizes
        )
        if not ok or len(names) != len(sizes):
            raise ValueError
        return {
            "axis_names": list(names),
            "axis_sizes": list(sizes),
            "specs": [None if s is None else tuple(axes(a) for a in s) for s in specs],
        }
    except (KeyError, TypeError, ValueError):
        raise ValueError("malformed placement") from None


def _placement(avals) -> dict[str, Any] | None:
    """How the inputs ``avals`` lie on the devices: the mesh's axis names and sizes and each
    input's partition spec (None: not placed), so that :func:`prefetch` can compile the
    program for the same placement before the call; None when no input is sharded."""
    meshes = [a.sharding.mesh for a in avals if isinstance(a.sharding, NamedSharding)]
    if not meshes:
        return None
    return {
        "axis_names": list(meshes[0].axis_names),
        "axis_sizes": list(meshes[0].axis_sizes),
        "specs": [
            tuple(a.sharding.spec) if isinstance(a.sharding, NamedSharding) else None for a in avals
        ],
    }


def _compile(entry: Mapping[str, Any], avals=None):
    """The entry's StableHLO compiled (through JAX's persistent cache) for inputs ``avals``
    (default: the exported program's own, placed as the inputs it was exported for, over this
    process's devices in their order)."""
    exported = jax.export.deserialize(entry["serialized"])
    if avals is None:
        shardings = [None] * len(exported.in_avals)
        placed = entry.get("placement")
        if placed is not None:
            sizes = tuple(placed["axis_sizes"])
            if is_multiprocess() or int(np.prod(sizes)) != jax.device_count():
                raise ValueError(f"placed over {sizes} devices; this process has others")
            mesh = Mesh(np.asarray(jax.devices()).reshape(sizes), tuple(placed["axis_names"]))
            shardings = [
                None if spec is None else NamedSharding(mesh, PartitionSpec(*spec))
                for spec in placed["specs"]
            ]
        avals = [
            jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)
            for a, s in zip(exported.in_avals, shardings, strict=True)
        ]
    return jax.jit(exported.call).lower(*avals).compile(compiler_options=COMPILER_OPTIONS)


# -- warm starts in the background ------------------------------------------------------------

_USED: list[Path] = []  # entries this process loaded or wrote, in order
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
        if p in _PREFETCHED or not p.is_file():
            continue
        fut: Future = Future()
        _PREFETCHED[p] = fut

        def work(p=p, fut=fut):
            try:
                header, entry = _read_entry(p)
                fut.set_result((header["ingredients"], entry, _compile(entry)))
            except Exception as e:  # the first call reads the file itself and reports it
                fut.set_exception(e)

        t = threading.Thread(target=work, name=f"{PREFETCH_THREAD}-{p.name}", daemon=True)
        if not _THREADS:
            atexit.register(_join_prefetch_threads)
        _THREADS.append(t)
        t.start()


PREFETCH_THREAD = "nsi_jax-prefetch"
_THREADS: list[threading.Thread] = []


def _join_prefetch_threads(timeout_s: float = 120.0) -> None:
    """At exit, wait for prefetches still compiling. A daemon thread inside XLA when the
    interpreter shuts down aborts the process ("terminate called ...", exit 134), e.g. after
    Ctrl-C or an error in the first seconds of a run that prefetched its programs."""
    deadline = time.monotonic() + timeout_s
    for t in _THREADS:
        t.join(max(0.0, deadline - time.monotonic()))


def _take_prefetched(path: Path, ingredients: Mapping[str, Any]):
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
        _prune(path.parent, keep=4 * MAX_ENTRIES, suffix=".json")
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


def _prune(directory: Path, keep: int = MAX_ENTRIES, suffix: str = SUFFIX) -> None:
    files = sorted(directory.glob(f"*{suffix}"), key=lambda p: p.stat().st_mtime, reverse=True)
    for p in files[keep:]:
        p.unlink(missing_ok=True)


@functools.lru_cache(maxsize=32)
def robot_digest(robot) -> str:
    """sha256 of everything of a Robot that a traced program can depend on: the compiled
    MuJoCo model, the MJX model's arrays, ids, limits and postures."""
    import mujoco

    h = hashlib.sha256()
    mj = robot.mj_model
    buf = np.zeros(mujoco.mj_sizeModel(mj), np.uint8)
    mujoco.mj_saveModel(mj, None, buf)
    h.update(buf.tobytes())
    leaves, treedef = jax.tree.flatten(robot.mjx_model)
    h.update(_tree_text(treedef).encode())
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    for field in ("name", "ee_site", "ee_site_id", "ee_body_id", "n", "joint_names"):
        h.update(repr(getattr(robot, field)).encode())
    for field in ("q0", "torque_limits", "velocity_limits", "q_limits"):
        h.update(np.ascontiguousarray(np.asarray(getattr(robot, field), np.float64)).tobytes())
    return h.hexdigest()
