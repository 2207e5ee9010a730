"""Make MJX fast on CPU: the XLA flags that have to be set before jax creates its CPU backend.

With jax >= 0.7.1, XLA's newer CPU fusion emitters make MJX 100-600x slower on CPU
(measured here: one batch-64 ``vmap(mjx.kinematics)`` 842 ms vs 1.46 ms with the flag; the same
regression is reported upstream). ``--xla_cpu_use_fusion_emitters=false`` restores the
old code path. XLA reads ``XLA_FLAGS`` once, when the first backend is created, so the flag is
added at ``import nsi_jax`` time; if jax's backend already exists without it, a warning says how
to fix that.

One CPU device per usable core: XLA runs a program's operations one after the other and
spreads only the large ones over the cores, and the batched episode programs are thousands of
small operations, so one CPU device leaves a 2-core machine's second core mostly idle. With
``--xla_force_host_platform_device_count=<cores>`` the engine and the tuner shard their
episodes over the cores (as they do over several GPUs): measured on a 2-core machine, the
256 x 500-step forward rollout 1.03 -> 0.53 s and its gradient 5.5 -> 2.6 s, a warm
``simulate --episodes 1024 --duration 1`` 9.8-12.2 -> 6.8-7.0 s per process. Set
``NSI_JAX_CPU_DEVICES=1`` (or any count) before importing nsi_jax to choose otherwise; a
count already in ``XLA_FLAGS`` is kept. Only the host (CPU) platform's device count changes:
GPU devices are untouched, and a program that is not sharded still runs on the first device.
"""

from __future__ import annotations

import os
import sys
import warnings

FLAG_NAME = "xla_cpu_use_fusion_emitters"
FLAG = f"--{FLAG_NAME}=false"

DEVICES_FLAG_NAME = "xla_force_host_platform_device_count"
DEVICES_ENV = "NSI_JAX_CPU_DEVICES"

_state: dict[str, object] = {"action": "not-run", "backend_was_initialized": False}
_devices_state: dict[str, object] = {"action": "not-run", "wanted": None, "source": None}


class XlaFlagWarning(UserWarning):
    """jax was initialized before nsi_jax could set the fast-CPU flag."""


def backend_initialized() -> bool:
    """True if jax is imported and has already created a backend (flags then are fixed)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved; assume the worst
        return True


def ensure_flag() -> str:
    """Add the flag to ``XLA_FLAGS`` unless the user already chose a value for it.

    Returns what happened: ``"added"``, ``"user-set"`` (the user's own value is kept) or
    ``"too-late"`` (jax's backend existed already without the flag; a warning is emitted once).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    initialized = backend_initialized()
    _state["backend_was_initialized"] = initialized
    if FLAG_NAME in flags:
        _state["action"] = "user-set"
        return "user-set"
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    if initialized:
        _state["action"] = "too-late"
        warnings.warn(
            "jax's CPU backend was created before nsi_jax was imported, without "
            f"{FLAG}; MJX on CPU will be 100-600x slower. Fix: import nsi_jax before any jax "
            f"array is created, or start Python with XLA_FLAGS='{FLAG}'.",
            XlaFlagWarning,
            stacklevel=3,
        )
        return "too-late"
    _state["action"] = "added"
    return "added"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. under taskset or a container
    limit), else the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - platforms without affinity masks
        return max(1, os.cpu_count() or 1)


def cpu_devices_wanted() -> tuple[int, str]:
    """How many CPU devices nsi_jax asks XLA for, and why: ``$NSI_JAX_CPU_DEVICES`` if set,
    else the usable cores. A value that is not a positive integer warns and falls back to the
    cores."""
    raw = os.environ.get(DEVICES_ENV, "").strip()
    cores = usable_cores()
    per_core = (cores, f"one per usable core; ${DEVICES_ENV} chooses")
    if not raw:
        return per_core
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        warnings.warn(
            f"{DEVICES_ENV}={raw!r} is not a positive integer; using {cores} CPU devices (the "
            f"usable cores). Fix: set {DEVICES_ENV} to a count such as 1 or {cores}.",
            XlaFlagWarning,
            stacklevel=3,
        )
        return per_core
    return n, f"set by ${DEVICES_ENV}"


def ensure_cpu_devices() -> str:
    """Ask XLA for one CPU device per usable core (``cpu_devices_wanted``) unless
    ``XLA_FLAGS`` already names a count.

    Returns ``"added"``, ``"user-set"``, ``"one"`` (one device wanted: nothing to add) or
    ``"too-late"`` (jax's backend existed already; its device count stays, silently: this is
    speed, not correctness, and ``nsi-jax info`` shows it).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if DEVICES_FLAG_NAME in flags:
        _devices_state.update(action="user-set", wanted=None, source="the count in XLA_FLAGS")
        return "user-set"
    n, source = cpu_devices_wanted()
    _devices_state.update(wanted=n, source=source)
    if n == 1:
        _devices_state["action"] = "one"
        return "one"
    if backend_initialized():
        _devices_state.update(action="too-late", source="jax was initialized first: its count")
        return "too-late"
    os.environ["XLA_FLAGS"] = f"{flags} --{DEVICES_FLAG_NAME}={n}".strip()
    _devices_state["action"] = "added"
    return "added"


def devices_state() -> dict[str, object]:
    """What ``ensure_cpu_devices`` did (for ``nsi-jax info``)."""
    return dict(_devices_state)


def flag_state() -> dict[str, object]:
    """What ``ensure_flag`` did and whether the flag is in effect now (for ``nsi-jax info``)."""
    flags = os.environ.get("XLA_FLAGS", "")
    in_env = FLAG in flags.split()
    effective = in_env and _state["action"] in ("added", "user-set")
    return {
        "XLA_FLAGS": flags,
        "action": _state["action"],
        "flag_in_env": in_env,
        "in_effect": bool(effective),
    }
