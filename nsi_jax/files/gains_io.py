"""Canonical gains YAML: ``save_gains(path, gains, robot)`` and ``load_gains(path, robot)``.

Format (version 1). Units are SI; rows/columns of task matrices are ``[x, y, z, rx, ry, rz]``
in the world frame (translational block [N/m], rotational block [Nm/rad]), null-space
matrices are per joint in the robot's joint order ([Nm/rad], [N/m] for slide joints)::

    nsi_jax_gains: 1            # format version (required)
    robot: panda                # robot name the gains are for (required; checked on load)
    task:
      # stiffness: either the diagonal form ...
      stiffness:
        translational_N_per_m: [200.0, 200.0, 200.0]
        rotational_Nm_per_rad: [10.0, 10.0, 10.0]
      # ... or a full symmetric positive definite 6x6 matrix:  stiffness: [[...], ...]
      damping_mode: inertia     # inertia | unit_mass | absolute
      damping: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      # inertia / unit_mass: 6 damping ratios ξ (> 0, dimensionless);
      # absolute: 6 diagonal values or a symmetric PSD 6x6 matrix [N s/m, Nm s/rad]
    nullspace:
      stiffness_Nm_per_rad: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
      # n diagonal values (>= 0) or a symmetric PSD n x n matrix
      damping_mode: inertia     # inertia | unit_mass | absolute
      damping: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      # inertia / unit_mass: n ratios ξ (>= 0); absolute: n diagonal values or n x n matrix
    meta: {}                    # optional free-form provenance (ignored on load)

``damping_mode`` meanings are those of :class:`nsi_jax.Gains` ("inertia": ratios relative to
the actual inertia by double diagonalization; "unit_mass": ``D = 2 ξ √K`` per axis;
"absolute": the damping matrix itself). Exported gains never include gravity compensation.

Unknown keys are rejected by name; a wrong robot, wrong lengths, non-numbers, non-finite or
negative values raise :class:`nsi_jax.ConfigError` naming the file, the field and the fix. The
result is checked with :meth:`Gains.validate` (symmetry, definiteness). Files are written
atomically (a temporary file in the same folder, then ``os.replace``), and an existing file is
only replaced with ``overwrite=True``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import yaml

from ..errors import ConfigError
from ..law.gains import DAMPING_MODES, Gains
from ..plant.robot import Robot
from ..runtime.atomic import write_text
from ..runtime.config import safe_load

FORMAT_KEY = "nsi_jax_gains"
FORMAT_VERSION = 1

_TOP_KEYS = (FORMAT_KEY, "robot", "task", "nullspace", "meta")
_TASK_KEYS = ("stiffness", "damping_mode", "damping")
_TASK_DIAG_KEYS = ("translational_N_per_m", "rotational_Nm_per_rad")
_NULL_KEYS = ("stiffness_Nm_per_rad", "damping_mode", "damping")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


# ---------------------------------------------------------------------------------------------
# writing


def _num(x: Any) -> float:
    """Shortest decimal that round-trips in the array's own precision (float32 stays short)."""
    return float(str(x))


def _list(v: np.ndarray) -> list:
    if v.ndim == 0:
        return _num(v)
    return [_list(x) for x in v]


def _is_diagonal(A: np.ndarray) -> bool:
    return bool(np.all(A == np.diag(np.diagonal(A))))


def _damping_out(D: np.ndarray, mode: str) -> list:
    if mode == "absolute" and _is_diagonal(D):
        return _list(np.diagonal(D))
    return _list(D)


def gains_to_dict(gains: Gains, robot: Robot, meta: Mapping[str, Any] | None = None) -> dict:
    """The canonical (YAML-ready) mapping of ``gains`` for ``robot`` (see the module doc)."""
    gains.validate(robot.n)
    K_task = np.asarray(gains.K_task)
    K_null = np.asarray(gains.K_null)
    if _is_diagonal(K_task):
        d = np.diagonal(K_task)
        stiffness: Any = {
            "translational_N_per_m": _list(d[:3]),
            "rotational_Nm_per_rad": _list(d[3:]),
        }
    else:
        stiffness = _list(K_task)
    out: dict[str, Any] = {
        FORMAT_KEY: FORMAT_VERSION,
        "robot": robot.name,
        "task": {
            "stiffness": stiffness,
            "damping_mode": gains.task_damping,
            "damping": _damping_out(np.asarray(gains.D_task), gains.task_damping),
        },
        "nullspace": {
            "stiffness_Nm_per_rad": _list(np.diagonal(K_null))
            if _is_diagonal(K_null)
            else _list(K_null),
            "damping_mode": gains.null_damping,
            "damping": _damping_out(np.asarray(gains.D_null), gains.null_damping),
        },
    }
    if meta:
        out["meta"] = dict(meta)
    return out


def save_gains(
    path: str | Path,
    gains: Gains,
    robot: Robot,
    overwrite: bool = False,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``gains`` for ``robot`` as canonical YAML to ``path`` (atomically); returns the path.

    Raises:
      ConfigError: the gains are invalid, the folder does not exist, or ``path`` exists and
        ``overwrite`` is False.
    """
    p = Path(path).expanduser()
    data = gains_to_dict(gains, robot, meta)
    if not p.parent.is_dir():
        raise ConfigError(f"{p}: folder '{p.parent}' does not exist; create it first")
    if p.exists() and not overwrite:
        raise ConfigError(
            f"{p}: file exists; choose another path or pass overwrite=True to replace it"
        )
    header = (
        "# nsi_jax gains, format: nsi_jax/files/gains_io.py. Task rows/cols: x y z rx ry rz"
        " (world\n"
        "# frame); stiffness [N/m | Nm/rad]; damping: ratios or [N s/m | Nm s/rad] by mode.\n"
    )
    text = header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    try:
        write_text(p, text, overwrite)
    except FileExistsError:
        raise ConfigError(
            f"{p}: file exists; choose another path or pass overwrite=True to replace it"
        ) from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot write: {e.strerror or e}") from e
    return p


# ---------------------------------------------------------------------------------------------
# reading


def _check_keys(value: Any, where: str, allowed: tuple[str, ...], required: tuple[str, ...]):
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping with keys {list(allowed)}")
    unknown = sorted(str(k) for k in set(value) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {list(allowed)}")
    missing = [k for k in required if k not in value]
    if missing:
        raise ConfigError(f"{where}: required key(s) {missing} missing")


def _numbers(value: Any, where: str) -> np.ndarray:
    """A nested list of plain numbers (no bools, no strings) as float64."""

    def check(v: Any) -> None:
        if isinstance(v, (list, tuple)):
            for x in v:
                check(x)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}: expected numbers, got {v!r}")

    check(value)
    try:
        a = np.asarray(value, dtype=np.float64)
    except ValueError:
        raise ConfigError(f"{where}: rows have different lengths") from None
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: values must be finite (no .nan / .inf), got {a.tolist()}")
    if np.any(np.abs(a) > _FLOAT32_MAX):  # the gains are float32 on the device
        raise ConfigError(f"{where}: values must be below {_FLOAT32_MAX:.3g}, got {a.tolist()}")
    return a


def _vector_or_matrix(value: Any, where: str, k: int, what: str, positive: bool) -> np.ndarray:
    """(k, k) matrix from k diagonal values or a k x k nested list; sign checked on values
    (diagonal form) or on the diagonal (matrix form; definiteness by Gains.validate)."""
    a = _numbers(value, where)
    rel = "> 0" if positive else ">= 0"
    if a.ndim == 0:
        a = np.full(k, float(a))
    if a.shape == (k,):
        bad = a <= 0 if positive else a < 0
        if np.any(bad):
            raise ConfigError(f"{where}: values must be {rel}, got {a.tolist()}")
        return np.diag(a)
    if a.shape == (k, k):
        d = np.diagonal(a)
        if np.any(d <= 0 if positive else d < 0):
            raise ConfigError(f"{where}: diagonal entries must be {rel}, got {d.tolist()}")
        return a
    raise ConfigError(
        f"{where}: expected {k} values ({what}) or a {k}x{k} matrix, got shape {list(a.shape)}"
    )


def _vector(
    value: Any, where: str, k: int, what: str, positive: bool, kind: str = ""
) -> np.ndarray:
    """k values (a scalar is broadcast), each > 0 (``positive``) or >= 0."""
    a = _numbers(value, where)
    if a.ndim == 0:
        a = np.full(k, float(a))
    if a.shape != (k,):
        raise ConfigError(f"{where}: expected {k} {kind}values ({what}), got shape {list(a.shape)}")
    if np.any(a <= 0 if positive else a < 0):
        rel = "> 0" if positive else ">= 0"
        raise ConfigError(f"{where}: values must be {rel}, got {a.tolist()}")
    return a


def _ratios(value: Any, where: str, k: int, what: str, positive: bool) -> np.ndarray:
    return _vector(value, where, k, what, positive, kind="damping-ratio ")


def _mode(value: Any, where: str) -> str:
    if value not in DAMPING_MODES:
        raise ConfigError(f"{where}: unknown damping mode {value!r}; choose one of {DAMPING_MODES}")
    return value


def gains_from_dict(data: Any, robot: Robot, source: str | Path | None = None) -> Gains:
    """Validated :class:`Gains` (in ``robot.dtype``) from the canonical mapping; with
    ``source`` (the file it came from) every error message starts with that path."""
    if source is not None:
        try:
            return gains_from_dict(data, robot)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from e
    n = robot.n
    _check_keys(data, "top level", _TOP_KEYS, (FORMAT_KEY, "robot", "task", "nullspace"))
    version = data[FORMAT_KEY]
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ConfigError(
            f"{FORMAT_KEY}: unsupported format version {version!r}; this nsi_jax reads "
            f"version {FORMAT_VERSION}"
        )
    if data["robot"] != robot.name:
        raise ConfigError(
            f"robot: the gains are for {data['robot']!r}, not for {robot.name!r}; use gains "
            f"made for {robot.name!r} or load robot {data['robot']!r}"
        )
    if "meta" in data and data["meta"] is not None and not isinstance(data["meta"], Mapping):
        raise ConfigError("meta: expected a mapping (free-form provenance)")

    task = data["task"]
    _check_keys(task, "task", _TASK_KEYS, _TASK_KEYS)
    st = task["stiffness"]
    if isinstance(st, Mapping):
        _check_keys(st, "task.stiffness", _TASK_DIAG_KEYS, _TASK_DIAG_KEYS)
        kt = _vector(
            st["translational_N_per_m"], "task.stiffness.translational_N_per_m", 3, "x y z", True
        )
        kr = _vector(
            st["rotational_Nm_per_rad"], "task.stiffness.rotational_Nm_per_rad", 3, "rx ry rz", True
        )
        K_task = np.diag(np.concatenate([kt, kr]))
    else:
        K_task = _vector_or_matrix(st, "task.stiffness", 6, "x y z rx ry rz", True)
    task_mode = _mode(task["damping_mode"], "task.damping_mode")
    if task_mode == "absolute":
        D_task = _vector_or_matrix(task["damping"], "task.damping", 6, "x y z rx ry rz", True)
    else:
        D_task = _ratios(task["damping"], "task.damping", 6, "x y z rx ry rz", True)

    null = data["nullspace"]
    _check_keys(null, "nullspace", _NULL_KEYS, _NULL_KEYS)
    joints = f"one per joint of {robot.name}"
    K_null = _vector_or_matrix(
        null["stiffness_Nm_per_rad"], "nullspace.stiffness_Nm_per_rad", n, joints, False
    )
    null_mode = _mode(null["damping_mode"], "nullspace.damping_mode")
    if null_mode == "absolute":
        D_null = _vector_or_matrix(null["damping"], "nullspace.damping", n, joints, False)
    else:
        D_null = _ratios(null["damping"], "nullspace.damping", n, joints, False)

    gains = Gains(
        K_task=jnp.asarray(K_task, robot.dtype),
        D_task=jnp.asarray(D_task, robot.dtype),
        K_null=jnp.asarray(K_null, robot.dtype),
        D_null=jnp.asarray(D_null, robot.dtype),
        task_damping=task_mode,
        null_damping=null_mode,
    )
    names = {
        "K_task": "task.stiffness",
        "D_task": "task.damping",
        "K_null": "nullspace.stiffness_Nm_per_rad",
        "D_null": "nullspace.damping",
    }
    try:
        return gains.validate(n)
    except ConfigError as e:
        msg = str(e)
        for internal, field in names.items():
            if msg.startswith(internal + ":"):
                msg = field + msg[len(internal) :]
        raise ConfigError(msg) from None


def read_yaml(path: str | Path, what: str = "gains file") -> Any:
    """The parsed YAML of ``path``; ConfigError ``"<path>: <what> not found"``, ``"cannot
    read <what>"`` or ``"not valid YAML"`` otherwise (shared by every gains reader)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise ConfigError(f"{p}: {what} not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read {what}: {e}") from e
    try:
        return safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {' '.join(str(e).split())}") from e


def load_gains(path: str | Path, robot: Robot) -> Gains:
    """Read canonical gains YAML for ``robot`` (see the module docstring for the format).

    Raises:
      ConfigError: file missing/unreadable, not YAML, or any field invalid; the message starts
        with the path and names the field.
    """
    p = Path(path).expanduser()
    return gains_from_dict(read_yaml(p), robot, source=p)


def canonical_family(meta: Mapping[str, Any]) -> tuple[str | None, dict[str, Any]]:
    """The robot-side family a canonical file's gains are in: ``meta.robot_side`` (written by
    ``nsi-jax import``) or ``meta.family`` / ``meta.family_options`` (``tune --family``);
    (None, {}) for gains of nsi_jax's own law."""
    side = meta.get("robot_side") if isinstance(meta.get("robot_side"), Mapping) else {}
    family = side.get("family") or meta.get("family")
    options = side.get("options") or meta.get("family_options") or {}
    return family, dict(options)
