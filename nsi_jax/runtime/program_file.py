"""The program cache's entry files: their layout, reading, checking and compiling, pruning.

An entry is ``MAGIC``, an 8-byte header length, a JSON header (key ingredients, body size and
sha256, the input placement, PRNG key kinds, the output tree as plain data:
:mod:`nsi_jax.runtime.tree_data`) and ``jax.export``'s serialized StableHLO.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .distributed import is_multiprocess
from .jit import COMPILER_OPTIONS
from .tree_data import tree_from_data

MAGIC = b"NSIPROG2\n"  # 2: JSON header + serialized jax.export bytes (1 was a pickle)
SUFFIX = ".nsiprog"
MAX_ENTRIES = 64  # oldest entries beyond this are deleted when a new one is written


def read_entry(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(header, entry) of the file at ``path``, the entry's output tree still as data (see
    :func:`with_out_tree`); raises ValueError if it is not a complete, intact, well-formed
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
        "placement": placement_from_data(program.get("placement")),
        "in_key_impls": key_impls(program.get("in_key_impls")),
        "out_key_impls": key_impls(program.get("out_key_impls")),
        "out_tree_data": program.get("out_tree"),
    }
    return header, entry


def with_out_tree(entry: Mapping[str, Any], n_inputs: int) -> dict[str, Any]:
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


def check_outputs(compiled, entry: Mapping[str, Any]) -> None:
    """ValueError unless the compiled program's outputs are what the header says they are (as
    many, PRNG key data of the recorded kind where it records one), so the calls cannot fail."""
    outs = jax.tree.leaves(compiled.out_info)
    if len(outs) != len(entry["out_key_impls"]):
        raise ValueError(f"{len(outs)} outputs, {len(entry['out_key_impls'])} recorded")
    for out, impl in zip(outs, entry["out_key_impls"], strict=True):
        if impl is not None:
            wrap = functools.partial(jax.random.wrap_key_data, impl=impl)
            jax.eval_shape(wrap, jax.ShapeDtypeStruct(out.shape, out.dtype))


def key_impls(data) -> list[str | None]:
    if not isinstance(data, list) or not all(x is None or isinstance(x, str) for x in data):
        raise ValueError("malformed PRNG key kinds")
    return data


def placement_from_data(data) -> dict[str, Any] | None:
    """A placement as :func:`placement` made it, from its JSON form (lists back to tuples)."""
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


def placement(avals) -> dict[str, Any] | None:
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


def compile_entry(entry: Mapping[str, Any], avals=None):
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


def prune(directory: Path, keep: int = MAX_ENTRIES, suffix: str = SUFFIX) -> None:
    files = sorted(directory.glob(f"*{suffix}"), key=lambda p: p.stat().st_mtime, reverse=True)
    for p in files[keep:]:
        p.unlink(missing_ok=True)
