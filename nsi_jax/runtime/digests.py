"""Digests of what a traced program depends on, for the program cache's keys.

:func:`source_digest`: nsi_jax's own source files (so an edited checkout never runs a stale
program); :func:`environment`: the versions, platform, device count, x64 and compiler options;
:func:`robot_digest`: everything of a robot that a trace can read; :func:`tree_text`: a pytree
structure as stable text.
"""

from __future__ import annotations

import functools
import hashlib
import re
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .jit import COMPILER_OPTIONS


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
    stored program runs: the command line (``cli/``), the benchmarks (``benchmarks/``), the
    identification (``identify/``: its programs are not stored) and the reports
    (``report.py``)."""
    pkg = Path(__file__).resolve().parents[1]  # nsi_jax/
    skip_dirs = ("cli", "benchmarks", "identify")
    return package_digest(pkg, skip_names=("report.py",), skip_dirs=skip_dirs)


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


def tree_text(treedef) -> str:
    """``str(treedef)`` without memory addresses (static numpy fields of an ``mjx.Model`` print
    as wrapper objects; their contents are covered by the model digest)."""
    return re.sub(r" object at 0x[0-9a-fA-F]+", "", str(treedef))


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
    h.update(tree_text(treedef).encode())
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    for field in ("name", "ee_site", "ee_site_id", "ee_body_id", "n", "joint_names"):
        h.update(repr(getattr(robot, field)).encode())
    for field in ("q0", "torque_limits", "velocity_limits", "q_limits"):
        h.update(np.ascontiguousarray(np.asarray(getattr(robot, field), np.float64)).tobytes())
    return h.hexdigest()
