"""The robot-side controllers' laws as configurations of our one law
(:mod:`nsi_jax.law.controller`).

A gain set tuned in simulation is only worth exporting if the simulation runs the law the robot
will run. Each robot-side controller ("family") is therefore a :class:`ControllerConfig` of the
same law, ``τ = g + Jᵀ F + clip(P τ₀) [+ C q̇]`` with the family's error convention, projector,
damping rule and output stages; its gains are a canonical :class:`Gains`. Facts were read from
the packages' public sources (equations only; no code carried over):

``franka_ros2`` — Cartesian impedance example controller (franka_ros2
``franka_example_controllers/src/cartesian_impedance_example_controller.cpp`` and its
``pseudo_inversion.hpp``, as stored at commits 14a8aeb / 20945ce; the orientation error is
libfranka's ``examples/cartesian_impedance_control.cpp`` one). franka_ros (ROS 1,
``cartesian_impedance_example_controller.cpp``) has, since 2018-11, the same law (the same
quaternion-vector orientation error, λ = 0.2 projector, 2√K damping, Coriolis) plus a 1 Nm
per-step torque-rate clamp: emulate it with ``family_config("franka_ros2",
{"max_delta_tau_Nm": 1.0})``. Its ``compliance_param.cfg`` defaults are 200 N/m, 10 Nm/rad and
0.5 Nm/rad (ranges 0–400, 0–30, 0–100).

* ``e = (p − p_d, −R · vec(q⁻¹ q_d))`` after flipping q to the hemisphere of q_d: the vector
  part of the error quaternion of ``R R_dᵀ`` (``rotation_error="quaternion"``);
* ``τ_task = Jᵀ (−K e − D J q̇)``, K = diag(k_t I₃, k_r I₃) (scalars), D = 2√K (unit mass);
* ``τ_ns = (I − Jᵀ pinv_λ(Jᵀ)) (k_n (q_d,n − q) − 2√k_n q̇)``, pinv_λ the SVD-damped
  pseudo-inverse with λ = 0.2 (``pinv_damping=0.2``, projector "kinematic"; it leaks null-space
  torque into the task by ~λ²/σ²);
* ``τ_d = τ_task + τ_ns + coriolis`` (``coriolis_compensation=True``); the robot adds g.
  The ROS 2 example has no torque-rate clamp (option ``max_delta_tau_Nm``, e.g. 1.0 as in the
  ROS 1 example; libfranka's optional 1000 Nm/s limiter is the spec's
  ``torque_rate_limit_Nm_per_s``).

``crisp`` — crisp_controllers ``CartesianController`` (``src/cartesian_controller.cpp``,
``src/cartesian_controller.yaml``, ``include/crisp_controllers/utils/pseudo_inverse.hpp``,
``torque_rate_saturation.hpp``, ``fiters.hpp``; commits 0ea6f6d / 5075de9, per-axis gains):

* ``e = (p_d − p, log3(R_d Rᵀ))`` in the world frame (= −x̃ of our axis-angle law), each
  component clamped to ``error_clip`` (0.1 m, 0.5 rad: ``error_clip="per_axis"``);
* ``τ_task = Jᵀ (K e − D J q̇)``, K = diag(k_pos_*, k_rot_*), D_ii = d_* if d_* > 0 else 2√K_ii;
* null space: ``P (K_n (q_ref − q) − D_n q̇)`` with K_n = stiffness·weights, D_n =
  damping·weights if damping > 0 else 2√K_n; P by ``projector_type``: kinematic
  ``I − pinv_ε(J) J`` (ε = ``nullspace.regularization``, 1e-6), dynamic ``I − Jᵀ J̄ᵀ``,
  ``J̄ = M⁻¹ Jᵀ pinv_ε(J M⁻¹ Jᵀ)`` (ε = ``operational_space_regularization``, 0.01), or I;
  then each component clamped to ±``nullspace.max_tau`` (5 Nm: ``null_torque_limit_Nm``);
* ``+ C q̇`` if ``use_coriolis_compensation`` (default off), ``+ g`` if
  ``use_gravity_compensation`` (default off: a Franka adds g itself);
* ``τ ← τ_prev + clamp(τ − τ_prev, ±max_delta_tau)`` (0.5 Nm, ``limit_torques`` on), then
  ``τ ← (1 − α) τ_prev + α τ`` with α = ``filter.output_torque`` (0.5: ``torque_filter``).
* Not modelled: joint-limit repulsion (zero farther than ``safe_range`` = 0.1 rad from a
  limit), friction compensation (off by default), the EMA filters of q, q̇, targets and gains,
  operational-space mode (off by default).

``cartesian_impedance_controller`` — M. Mayr et al.'s Cartesian-Impedance-Controller
(``src/cartesian_impedance_controller.cpp``, the version with ``calculateCommandedTorques``
and ``tau_c_``; ``src/pseudo_inversion.h`` at d3f88a0;
``src/cartesian_impedance_controller_parameters.yaml`` at 05bac87, the ROS 2 parameter file):

* ``e = (p − p_d, axis·angle of q q_d⁻¹)`` after the hemisphere flip (= log(R R_dᵀ));
* ``τ_task = Jᵀ (−K e − D J q̇)``, K per axis, D_ii = f_i · 2√K_ii (damping factors);
* ``τ_ns = (I − Jᵀ pinv_λ(Jᵀ)) (k_n (q_d,n − q) − d_n q̇)``, scalar k_n, d_n = f_n · 2√k_n,
  λ = 0.2 (the same damped SVD pseudo-inverse as Franka's);
* no Coriolis; ``τ_c ← τ_c + clamp(τ_d − τ_c, ±delta_tau_max)`` (1.0 Nm per step).
* Not modelled: the first-order filters of stiffness, pose, null-space target and wrench.

All three command the torque *without* gravity: the robot adds it. The family configs keep the
base config's ``gravity_compensation`` (default True): in simulation that stage is the robot's
gravity compensation, applied after the controller's rate clamp exactly as on the robot. (crisp
with ``use_gravity_compensation: true`` clamps and filters τ including g; our law clamps τ − g,
the same while g changes by less than the clamp per step.) None of the three clips the command
to the joint torque limits; the base config's ``saturate`` stands for the actuators.

Gains: the robot-side numbers map one to one onto :class:`Gains` (stiffness matrices; damping
"unit_mass" with ratios = the factor on 2√K, or "absolute"); Franka's rotational stiffness acts
on the quaternion error (≈ half the angle), so it is the number the robot file holds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError
from ..law.controller import PROJECTORS, ControllerConfig
from ..law.gains import Gains
from .family_names import FAMILIES as FAMILIES

if TYPE_CHECKING:
    from ..plant.robot import Robot

# Every option a robot-side file can carry (the shared interface of issue 11), plus three
# crisp-only ones that change its law: nullspace.max_tau, filter.output_torque and
# use_coriolis_compensation.
OPTIONS: tuple[str, ...] = (
    "nullspace_projector",
    "pinv_damping",
    "max_delta_tau_Nm",
    "max_position_error_m",
    "max_rotation_error_rad",
    "nullspace_max_tau_Nm",
    "output_torque_filter",
    "coriolis_compensation",
)

# crisp: the regularization of the pseudo-inverse in use depends on the projector
# (nullspace.regularization for "kinematic", operational_space_regularization for "dynamic").
CRISP_PINV_DAMPING = {"kinematic": 1e-6, "dynamic": 0.01, "none": None}

# The packages' own defaults of the law-affecting options; an option not listed for a family
# is fixed by its law (settable only to its fixed value, or None where that means "off").
FAMILY_OPTIONS: dict[str, dict[str, Any]] = {
    "franka_ros2": {
        "nullspace_projector": "kinematic",
        "pinv_damping": 0.2,
        "max_delta_tau_Nm": None,
    },
    "crisp": {
        "nullspace_projector": "kinematic",
        "pinv_damping": None,  # None: CRISP_PINV_DAMPING of the projector
        "max_delta_tau_Nm": 0.5,
        "max_position_error_m": 0.1,
        "max_rotation_error_rad": 0.5,
        "nullspace_max_tau_Nm": 5.0,
        "output_torque_filter": 0.5,
        "coriolis_compensation": False,
    },
    "cartesian_impedance_controller": {
        "nullspace_projector": "kinematic",
        "pinv_damping": 0.2,
        "max_delta_tau_Nm": 1.0,
    },
}

# Fixed parts of each family's law (not options).
_FIXED: dict[str, dict[str, Any]] = {
    "franka_ros2": {"rotation_error": "quaternion", "coriolis_compensation": True},
    "crisp": {"rotation_error": "axis_angle", "error_clip": "per_axis"},
    "cartesian_impedance_controller": {
        "rotation_error": "axis_angle",
        "coriolis_compensation": False,
    },
}

# Shipped default gains: (translational [N/m], rotational [Nm/rad or Nm per unit quaternion],
# null space [Nm/rad]), all critically damped on unit mass (factor 1 on 2√K).
# The controllers' declared defaults (nsi_jax.robot_formats.declarations, with sources):
# franka_ros2 150 / 10 / 20; crisp k_pos 500, k_rot 30, nullspace.stiffness 1 (d = −1 ⇒ 2√K);
# Mayr 200 / 20 / nullspace_stiffness 10, damping factors 1.
DEFAULT_GAINS: dict[str, tuple[float, float, float]] = {
    "franka_ros2": (150.0, 10.0, 20.0),
    "crisp": (500.0, 30.0, 1.0),
    "cartesian_impedance_controller": (200.0, 20.0, 10.0),
}


def _check_family(family: str) -> None:
    if family not in FAMILIES:
        raise ConfigError(
            f"family: unknown robot-side controller {family!r}; choose one of {FAMILIES}"
        )


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)


def _positive_or_none(name: str, v: Any) -> float | None:
    if v is None:
        return None
    if not _is_number(v):
        raise ConfigError(f"{name}: must be a positive number or None, got {v!r}")
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"{name}: must be a positive number or None, got {v!r}")
    return float(v)


def resolve_options(family: str, options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The family's options with its defaults filled in; raises ConfigError for an unknown
    option, one the family does not have (unless it is None, i.e. off), or a bad value."""
    _check_family(family)
    options = dict(options or {})
    for key in options:
        if key not in OPTIONS:
            raise ConfigError(f"{key}: unknown robot-side option; choose from {OPTIONS}")
    allowed = FAMILY_OPTIONS[family]
    out = dict(allowed)
    for key, value in options.items():
        if key == "nullspace_projector":
            if value not in PROJECTORS:
                raise ConfigError(
                    f"nullspace_projector: unknown projector {value!r}; choose one of {PROJECTORS}"
                )
            if family != "crisp" and value != "kinematic":
                raise ConfigError(
                    f"nullspace_projector: {family} always uses the kinematic projector; "
                    f"drop the option or set it to 'kinematic' (got {value!r})"
                )
        elif key not in allowed:
            fixed = _FIXED[family].get(key)
            if value is not None and value != fixed:
                raise ConfigError(
                    f"{key}: {family} has no such setting (its law fixes it); drop the option "
                    f"or set it to None (got {value!r})"
                )
            continue
        if key == "pinv_damping" and value is not None:
            if not (_is_number(value) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"pinv_damping: must be a number >= 0, got {value!r}")
            value = float(value)
        elif key == "output_torque_filter" and value is not None:
            if not (_is_number(value) and np.isfinite(value) and 0 < value <= 1):
                raise ConfigError(f"output_torque_filter: must be in (0, 1] or None, got {value!r}")
            value = float(value)
        elif key == "coriolis_compensation":
            if not isinstance(value, bool | np.bool_):
                raise ConfigError(f"coriolis_compensation: must be True or False, got {value!r}")
            value = bool(value)
        elif key in ("max_delta_tau_Nm", "max_position_error_m", "max_rotation_error_rad"):
            value = _positive_or_none(key, value)
        elif key == "nullspace_max_tau_Nm":
            value = _positive_or_none(key, value)
        out[key] = value
    if family == "crisp" and out["pinv_damping"] is None:
        out["pinv_damping"] = CRISP_PINV_DAMPING[out["nullspace_projector"]]
    if family != "crisp" and out["pinv_damping"] is None:
        out["pinv_damping"] = FAMILY_OPTIONS[family]["pinv_damping"]
    return out


def family_config(
    family: str,
    options: Mapping[str, Any] | None = None,
    base: ControllerConfig | None = None,
) -> ControllerConfig:
    """The :class:`ControllerConfig` that makes our law run ``family``'s law.

    Args:
      family: one of :data:`FAMILIES`.
      options: law-affecting settings of the robot-side file (:data:`OPTIONS`), each optional
        (absent: the package's default, :data:`FAMILY_OPTIONS`; None: off where that exists).
      base: the config whose other fields are kept (saturation, control period, the robot's
        own torque-rate limit, gravity compensation = the robot adding g); default
        ``ControllerConfig()``. Feedforward is switched off (none of the families has it).

    Raises:
      ConfigError: unknown family or option, or an option value the family cannot take.
    """
    opt = resolve_options(family, options)
    base = ControllerConfig() if base is None else base
    fixed = _FIXED[family]
    projector = opt["nullspace_projector"]
    return dataclasses.replace(
        base,
        projector=projector,
        pinv_damping=opt["pinv_damping"] if projector != "none" else None,
        feedforward=False,
        rotation_error=fixed["rotation_error"],
        coriolis_compensation=bool(
            opt.get("coriolis_compensation", fixed.get("coriolis_compensation", False))
        ),
        max_delta_tau_Nm=opt["max_delta_tau_Nm"],
        error_clip=fixed.get("error_clip", "norm"),
        max_position_error_m=opt.get("max_position_error_m"),
        max_rotation_error_rad=opt.get("max_rotation_error_rad"),
        null_torque_limit_Nm=opt.get("nullspace_max_tau_Nm"),
        torque_filter=opt.get("output_torque_filter"),
    )


# ---- gains -------------------------------------------------------------------------------------


def _effective_damping(K: np.ndarray, D: np.ndarray, mode: str) -> np.ndarray | None:
    """The damping matrix the law uses for a posture-independent mode; None for "inertia"."""
    if mode == "absolute":
        return D
    if mode == "unit_mass":
        zeta = np.broadcast_to(D, K.shape[:1])
        return np.diag(2.0 * zeta * np.sqrt(np.maximum(np.diag(K), 0.0)))
    return None


def _is_diagonal(A: np.ndarray, rtol: float = 1e-12) -> bool:
    off = A - np.diag(np.diag(A))
    return bool(np.all(np.abs(off) <= rtol * max(1.0, float(np.abs(A).max()))))


def _all_equal(v: np.ndarray, rtol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(v - v[0]) <= rtol * max(1.0, float(np.abs(v).max()))))


def _close(a: np.ndarray, b: np.ndarray, rtol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(a - b) <= rtol * max(1.0, float(np.abs(b).max()))))


def family_gains_check(family: str, gains: Gains) -> list[str]:
    """What ``family`` cannot represent about ``gains`` (empty list: exactly representable).

    Checks the stiffness structure (scalar / per-axis diagonal) and the damping rule of each
    family (2√K, factors on 2√K, or crisp's absolute per axis); inertia-aware damping depends on
    the posture and no family has it. Relative tolerance 1e-9 (float64 round trips of YAML).
    """
    _check_family(family)
    Kt = np.asarray(gains.K_task, np.float64)
    Kn = np.asarray(gains.K_null, np.float64)
    Dt = _effective_damping(Kt, np.asarray(gains.D_task, np.float64), gains.task_damping)
    Dn = _effective_damping(Kn, np.asarray(gains.D_null, np.float64), gains.null_damping)
    kt, kn = np.diag(Kt), np.diag(Kn)
    issues: list[str] = []
    if not _is_diagonal(Kt):
        issues.append("task stiffness not diagonal (the robot-side files hold per-axis values)")
    if not _is_diagonal(Kn):
        issues.append("null-space stiffness not diagonal")
    if Dt is None:
        issues.append("task damping is inertia-aware (posture dependent); no family has it")
    elif not _is_diagonal(Dt):
        issues.append("task damping not diagonal")
    if Dn is None:
        issues.append("null-space damping is inertia-aware (posture dependent)")
    elif not _is_diagonal(Dn):
        issues.append("null-space damping not diagonal")
    two_sqrt_kt = 2.0 * np.sqrt(np.maximum(kt, 0.0))
    two_sqrt_kn = 2.0 * np.sqrt(np.maximum(kn, 0.0))
    dt = None if Dt is None else np.diag(Dt)
    dn = None if Dn is None else np.diag(Dn)
    if family in ("franka_ros2", "cartesian_impedance_controller"):
        if not _all_equal(kn):
            issues.append("null-space stiffness not scalar (one value for all joints)")
    if family == "franka_ros2":
        if not (_all_equal(kt[:3]) and _all_equal(kt[3:])):
            issues.append("task stiffness not scalar (one translational, one rotational value)")
        if dt is not None and not _close(dt, two_sqrt_kt):
            issues.append("task damping not 2√K (franka_ros2 derives it, factor 1)")
        if dn is not None and not _close(dn, two_sqrt_kn):
            issues.append("null-space damping not 2√K_n (franka_ros2 derives it, factor 1)")
    elif family == "cartesian_impedance_controller":
        if dt is not None:
            factors = np.where(two_sqrt_kt > 0, dt / np.where(two_sqrt_kt > 0, two_sqrt_kt, 1.0), 0)
            if np.any((two_sqrt_kt == 0) & (dt != 0)):
                issues.append("task damping nonzero on an axis of zero stiffness (factor on 2√K)")
            if np.any(factors > 1.0 + 1e-9):
                issues.append("task damping factor > 1 (outside the ROS 2 parameter bounds [0, 1])")
        if dn is not None:
            f = dn / np.where(two_sqrt_kn > 0, two_sqrt_kn, 1.0)
            if np.any((two_sqrt_kn == 0) & (dn != 0)) or not _all_equal(f[two_sqrt_kn > 0]):
                issues.append("null-space damping not one factor on 2√K_n")
            elif np.any(f > 1.0 + 1e-9):
                issues.append("null-space damping factor > 1 (outside the parameter bounds [0, 1])")
    else:  # crisp
        if dt is not None and np.any((dt <= 0) & ~np.isclose(dt, two_sqrt_kt, rtol=1e-9)):
            issues.append("task damping 0 on an axis with stiffness (crisp reads d <= 0 as 2√K)")
        if dn is not None and not _close(dn, two_sqrt_kn):
            # explicit damping: D_n = damping · weights with K_n = stiffness · weights, i.e.
            # D_n proportional to K_n
            nz = kn > 0
            ratio = dn[nz] / kn[nz]
            if np.any(dn[~nz] != 0) or not (ratio.size and _all_equal(ratio)) or ratio[0] <= 0:
                issues.append(
                    "null-space damping neither 2√K_n nor proportional to K_n "
                    "(crisp: damping · weights with stiffness · weights)"
                )
    return issues


def family_default_gains(family: str, robot: Robot) -> tuple[Gains, dict[str, Any]]:
    """The package's shipped default gains as canonical :class:`Gains` (unit-mass damping,
    factor 1) and its default options (:data:`FAMILY_OPTIONS`, resolved)."""
    _check_family(family)
    kt, kr, kn = DEFAULT_GAINS[family]
    gains = Gains.diagonal(
        robot.n,
        translational=kt,
        rotational=kr,
        nullspace=kn,
        damping_ratio=1.0,
        null_damping_ratio=1.0,
        task_damping="unit_mass",
        null_damping="unit_mass",
        dtype=robot.dtype,
    )
    return gains, resolve_options(family)
