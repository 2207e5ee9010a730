"""What the robot-side formats share: the RobotSideGains record, parameter tables (key, unit,
documented range), flat/nested parameter maps, checks (finite, sign, ranges, robot bounds,
``clip``), the posture quantities for conversions (M, J from MuJoCo C, no jax compile), the
"what changed and by how much" lines, the header and the atomic write.

Conventions. Inside nsi_jax, a robot-side file's gains are a plain canonical :class:`Gains` *in
that controller's own convention* (its orientation error, its damping form), plus the
law-affecting ``options`` of :func:`nsi_jax.files.families.family_config`; re-simulating a
:class:`RobotSideGains` is ``family_config(rsg.family, rsg.options)`` with ``rsg.gains``.
Damping that the controller derives as ``2√K`` is ``"unit_mass"`` with ratio 1; a factor on
``2√K`` is ``"unit_mass"`` with that ratio; absolute damping is ``"absolute"``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..files.family_names import FAMILIES as FAMILIES

# Relative changes below this are float32 rounding of the written numbers, not a change.
REL_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class RobotSideGains:
    """Gains as a robot-side controller holds them.

    Attributes:
      gains: canonical :class:`nsi_jax.Gains` in the family's convention (e.g. franka_ros2's
        rotational stiffness acts on the quaternion vector part).
      family: one of :data:`FAMILIES`.
      options: law-affecting settings (``nullspace_projector``, ``pinv_damping``,
        ``max_delta_tau_Nm``, ``max_position_error_m``, ``max_rotation_error_rad``); only
        those the file sets, absent ones take the controller's defaults.
      controller_name: the ``<name>`` of ``<name>: ros__parameters:``.
      extra: ``{"params": {dotted key: value}}``, every documented parameter read from the
        file, so a re-export of unchanged gains writes the same numbers and keeps the
        non-gain settings.
    """

    gains: Any
    family: str
    options: dict
    controller_name: str
    extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Param:
    """A documented numeric parameter: dotted key, unit, documented range [lo, hi]."""

    key: str
    unit: str
    lo: float
    hi: float
    default: float | None = None


# ---------------------------------------------------------------------------------------------
# parameter maps


def flatten(tree: Mapping[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    """Nested ROS 2 parameter mapping -> ``{dotted.key: value}`` (dotted keys accepted too)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if not isinstance(k, str):
            raise ConfigError(f"{where}: parameter names must be strings, got {k!r}")
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            sub = flatten(v, where, key + ".")
            dup = sorted(set(sub) & set(out))
            out.update(sub)
        else:
            dup = [key] if key in out else []
            out[key] = v
        if dup:
            raise ConfigError(f"{where}: parameter {dup[0]!r} given twice; keep one")
    return out


def nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{dotted.key: value}`` -> nested mapping (insertion order kept)."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def number(params: Mapping[str, Any], key: str, where: str, default: float | None = None):
    """A finite real parameter (ints accepted, bools and strings refused)."""
    if key not in params:
        if default is None:
            raise ConfigError(f"{where}: required parameter '{key}' missing; add it")
        return float(default)
    v = params[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: '{key}' must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{where}: '{key}' must be finite, got {v!r}")
    return v


def check_keys(params: Mapping[str, Any], where: str, known: set[str], sections: set[str]):
    """Refuse keys that are neither a known gain key nor under a documented section."""
    for key in params:
        top = key.split(".")[0]
        if key in known or top in sections:
            continue
        raise ConfigError(
            f"{where}: unknown parameter '{key}' for this controller; check the spelling "
            f"(gain keys: {', '.join(sorted(known))})"
        )


def f32(x: float) -> float:
    """The number as written: shortest decimal of its float32 value (idempotent)."""
    return float(str(np.float32(x)))


# ---------------------------------------------------------------------------------------------
# checks


def check_ranges(
    values: dict[str, float],
    limits: Mapping[str, tuple[float, float, str]],
    clip: bool,
    fmt: str,
) -> list[str]:
    """Check ``values[key]`` against ``limits[key] = (lo, hi, source)``; clamp with ``clip``.

    Returns the "moved" lines (empty without clip). Raises ConfigError naming the value and
    the limit otherwise. ``values`` is updated in place when clipping.
    """
    moved = []
    for key, (lo, hi, sources) in limits.items():
        if key not in values:
            continue
        v = values[key]
        if lo <= v <= hi:
            continue
        bound, side = (lo, "below") if v < lo else (hi, "above")
        source = sources if isinstance(sources, str) else sources[0 if v < lo else 1]
        if not clip:
            raise ConfigError(
                f"{fmt}: {key} = {v:.6g} is {side} the {source} limit {bound:g} "
                f"(range {lo:g}..{hi:g}); change the gains, or pass --clip to clamp"
            )
        values[key] = f32(bound)
        moved.append(f"clipped {key}: {v:.6g} -> {bound:g} ({source} range {lo:g}..{hi:g})")
    return moved


ROBOT_BOUND_KEYS = {
    "translational": "translational_stiffness_N_per_m",
    "rotational": "rotational_stiffness_Nm_per_rad",
    "nullspace": "nullspace_stiffness_Nm_per_rad",
}


def narrow(
    lohi: tuple[float, float], source: str, robot, kind: str
) -> tuple[tuple[float, float], tuple[str, str]]:
    """A controller's range of a stiffness ``kind`` ("translational", "rotational",
    "nullspace") narrowed by the robot's ``gain_bounds``: ((low, high), (source of low,
    source of high)), so that a message blames the limit that binds."""
    lo, hi = lohi
    src = [source, source]
    bound = ROBOT_BOUND_KEYS[kind]
    if bound in robot.gain_bounds:
        rlo, rhi = robot.gain_bounds[bound]
        mine = f"{robot.name} robot.yaml gain_bounds"
        if rlo > lo:
            lo, src[0] = rlo, mine
        if rhi < hi:
            hi, src[1] = rhi, mine
    return (lo, hi), (src[0], src[1])


# ---------------------------------------------------------------------------------------------
# posture quantities (MuJoCo C, float64)


def posture_matrices(robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint inertia M (n, n) [kg m² ...] and end-effector site Jacobian J (6, n) (world frame,
    rows x y z rx ry rz) at posture ``q`` (n,), by ``mj_fullM`` / ``mj_jacSite``."""
    import mujoco

    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, dtype=np.float64)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)  # mujoco 3.17 bindings: (m, d, dst)
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, robot.ee_site_id)
    return 0.5 * (M + M.T), np.vstack([jacp, jacr])


def _sqrtm_psd(A: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(np.maximum(w, 0.0))) @ V.T


def _ratio_scaling(D1: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    s = np.sqrt(np.broadcast_to(np.asarray(zeta, dtype=np.float64), D1.shape[:1]))
    return s[:, None] * D1 * s[None, :]


def inertia_damping_np(K: np.ndarray, inertia: np.ndarray, zeta) -> np.ndarray:
    """Double-diagonalization damping (as :func:`nsi_jax.law.damping.inertia_damping`), numpy:
    ``D = diag(√ξ) 2 F sqrtm(F⁻¹ K F⁻ᵀ) Fᵀ diag(√ξ)``, ``inertia = F Fᵀ``."""
    F = np.linalg.cholesky(0.5 * (inertia + inertia.T))
    X = np.linalg.solve(F, K)  # F⁻¹ K
    B = np.linalg.solve(F, X.T).T  # F⁻¹ K F⁻ᵀ
    D1 = 2.0 * F @ _sqrtm_psd(B) @ F.T
    return _ratio_scaling(0.5 * (D1 + D1.T), zeta)


def task_inertia(J: np.ndarray, M: np.ndarray, lam: float = 1e-3) -> np.ndarray:
    """Λ = (J M⁻¹ Jᵀ + λ² I)⁻¹ (6, 6), by solves (λ as ControllerConfig.task_inertia_damping)."""
    A = J @ np.linalg.solve(M, J.T)
    A = 0.5 * (A + A.T) + lam**2 * np.eye(J.shape[0])
    Lam = np.linalg.solve(A, np.eye(J.shape[0]))
    return 0.5 * (Lam + Lam.T)


def absolute_damping(K: np.ndarray, D: np.ndarray, mode: str, inertia: np.ndarray | None):
    """Absolute damping matrix [N s/m | Nm s/rad] of a damping given by ``mode``."""
    if mode == "absolute":
        return np.asarray(D, dtype=np.float64)
    zeta = np.asarray(D, dtype=np.float64)
    if mode == "unit_mass":
        return np.diag(2.0 * zeta * np.sqrt(np.maximum(np.diagonal(K), 0.0)))
    return inertia_damping_np(K, inertia, zeta)


# ---------------------------------------------------------------------------------------------
# reporting helpers


def rel_change(new, old) -> float:
    """Largest relative change |new − old| / |old| (absolute where old = 0)."""
    new = np.asarray(new, dtype=np.float64)
    old = np.asarray(old, dtype=np.float64)
    den = np.where(np.abs(old) > 0, np.abs(old), 1.0)
    return float(np.max(np.abs(new - old) / den)) if new.size else 0.0


def fmt_vec(v) -> str:
    v = np.atleast_1d(np.asarray(v, dtype=np.float64))
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


def scalar_of(values: np.ndarray, what: str, unit: str) -> tuple[float, list[str]]:
    """One number for per-axis values: the geometric mean (arithmetic if any is 0), and the
    change line if they were not all equal."""
    v = np.asarray(values, dtype=np.float64)
    if np.all(v == v[0]):
        return float(v[0]), []
    if np.all(v > 0):
        s, kind = float(np.exp(np.mean(np.log(v)))), "geometric mean"
    else:
        s, kind = float(np.mean(v)), "arithmetic mean"
    return s, [
        f"{what} not isotropic {fmt_vec(v)} {unit} -> one value {s:.4g} ({kind}); "
        f"max relative change {100 * rel_change(np.full_like(v, s), v):.3g} %"
    ]


def offdiag_line(A: np.ndarray, what: str) -> list[str]:
    """Change line for dropped off-diagonal entries of a matrix (empty if diagonal)."""
    A = np.asarray(A, dtype=np.float64)
    off = A - np.diag(np.diagonal(A))
    big = float(np.max(np.abs(off))) if off.size else 0.0
    if big == 0.0:
        return []
    ref = float(np.max(np.abs(np.diagonal(A)))) or 1.0
    return [
        f"{what}: off-diagonal (coupling) terms dropped, largest {big:.4g} "
        f"({100 * big / ref:.3g} % of the largest diagonal entry)"
    ]


def compare_line(what: str, new, old, unit: str) -> list[str]:
    """Change line when ``new`` differs from ``old`` by more than REL_TOL."""
    r = rel_change(new, old)
    if r <= REL_TOL:
        return []
    return [f"{what}: {fmt_vec(old)} -> {fmt_vec(new)} {unit}; max relative change {100 * r:.3g} %"]
