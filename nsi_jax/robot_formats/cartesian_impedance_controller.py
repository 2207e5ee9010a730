"""Cartesian-Impedance-Controller (M. Mayr, J. Salt-Ducaju; ROS 2 port).

Keys (``<controller>: ros__parameters:``), from ``matthias-mayr/Cartesian-Impedance-Controller``
``src/cartesian_impedance_controller_parameters.yaml`` (generate_parameter_library definition
of the ROS 2 branch):

* ``stiffness.translation.{x,y,z}`` [N/m], range 0–2000, default 200;
  ``stiffness.rotation.{x,y,z}`` [Nm/rad], range 0–300, default 20;
  ``stiffness.nullspace_stiffness`` [Nm/rad], range 0–50, default 10 (one value, all joints).
* ``damping.translation.{x,y,z}``, ``damping.rotation.{x,y,z}``,
  ``damping.nullspace_damping``: damping *factors* on ``2√K``, range 0–1, default 1.
* ``delta_tau_max`` [Nm per step], range 0–1, default 1.

Law facts (the controller's README and base library): rotation error as axis-angle (no factor),
kinematic null-space projector ``I − Jᵀ (Jᵀ)⁺`` with the damped pseudo-inverse of
``src/pseudo_inversion.h`` (λ = 0.2). Other documented parameters (``filtering``, ``wrench``,
``verbosity``, ``joints``, ...) are passed through untouched. The factor range 0–1 means the
controller cannot be over-damped: factors above 1 are out of range (refused, or clipped with
``--clip``).

Arms: 7 joints only. The controller's null-space projector is built on a hard-coded 7 × 7
identity (``src/cartesian_impedance_controller.cpp``, master b2a6137), so another joint count
does not run; :func:`check_robot` refuses it.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from .common import Param, compare_line, f32, narrow, number, offdiag_line, scalar_of

FAMILY = "cartesian_impedance_controller"
DEFAULT_CONTROLLER_NAME = "cartesian_impedance_controller"
AXES = ("x", "y", "z")
STIFFNESS_KEYS = (
    *(f"stiffness.translation.{a}" for a in AXES),
    *(f"stiffness.rotation.{a}" for a in AXES),
)
DAMPING_KEYS = (
    *(f"damping.translation.{a}" for a in AXES),
    *(f"damping.rotation.{a}" for a in AXES),
)
PARAMS = (
    *(Param(k, "N/m", 0.0, 2000.0, 200.0) for k in STIFFNESS_KEYS[:3]),
    *(Param(k, "Nm/rad", 0.0, 300.0, 20.0) for k in STIFFNESS_KEYS[3:]),
    Param("stiffness.nullspace_stiffness", "Nm/rad", 0.0, 50.0, 10.0),
    *(Param(k, "1 (factor on 2 sqrt(K))", 0.0, 1.0, 1.0) for k in DAMPING_KEYS),
    Param("damping.nullspace_damping", "1 (factor on 2 sqrt(K_ns))", 0.0, 1.0, 1.0),
    Param("delta_tau_max", "Nm per step", 0.0, 1.0, 1.0),
)
GAIN_KEYS = tuple(p.key for p in PARAMS if p.key != "delta_tau_max")
OPTION_KEYS = ("delta_tau_max",)
SECTIONS = {
    "wrench_ee_frame",
    "update_frequency",
    "end_effector",
    "robot_description",
    "wrench",
    "filtering",
    "joints",
    "verbosity",
    "dynamic_reconfigure",
    "handle_trajectories",
}
PASSTHROUGH_KEYS = {"damping.update_damping_factors", "stiffness.update_stiffness"}
PINV_DAMPING = 0.2


def check_robot(robot) -> None:
    """7-joint arms only (the controller's projector is a hard-coded 7 × 7 identity)."""
    if robot.n != 7:
        raise ConfigError(
            f"--format {FAMILY}: this controller's null-space projector is a hard-coded 7 x 7 "
            f"identity, so it runs 7-joint arms only, not robot {robot.name!r} (n={robot.n}); "
            "choose --format crisp"
        )


def known_keys(robot) -> set[str]:
    return {*GAIN_KEYS, *OPTION_KEYS, *PASSTHROUGH_KEYS}


def from_law(law, robot) -> tuple[dict, list[str], list[str]]:
    changes: list[str] = []
    notes: list[str] = []
    K, D = law.K_task, law.D_task
    changes += offdiag_line(K, "task stiffness")
    changes += offdiag_line(D, "task damping")
    k = np.diagonal(K)
    factors = np.diagonal(D) / (2.0 * np.sqrt(k))
    params: dict = {}
    for key, v in zip(STIFFNESS_KEYS, k, strict=True):
        params[key] = f32(v)
    for key, v in zip(DAMPING_KEYS, factors, strict=True):
        params[key] = f32(v)
    if law.posture_dependent:
        notes.append(
            "damping factors = inertia-relative damping at the conversion posture / 2 sqrt(K)"
        )
    Kn, Dn = law.K_null, law.D_null
    changes += offdiag_line(Kn, "null-space stiffness")
    changes += offdiag_line(Dn, "null-space damping")
    kn, ch = scalar_of(np.diagonal(Kn), "null-space stiffness", "Nm/rad")
    changes += ch
    if kn > 0:
        fn, ch = scalar_of(
            np.diagonal(Dn) / (2 * np.sqrt(kn)), "null-space damping factor", "(on 2 sqrt(K_ns))"
        )
        changes += ch
        changes += compare_line(
            "null-space damping (factor x 2 sqrt(K_ns))",
            np.full(robot.n, fn * 2 * np.sqrt(kn)),
            np.diagonal(Dn),
            "Nm s/rad",
        )
    else:
        fn = 1.0
        if np.any(np.diagonal(Dn) > 0):
            changes.append(
                "null-space damping without null-space stiffness cannot be expressed "
                f"(factor on 2 sqrt(0) = 0): {np.diagonal(Dn).max():.4g} Nm s/rad -> 0"
            )
    params["stiffness.nullspace_stiffness"] = f32(kn)
    params["damping.nullspace_damping"] = f32(fn)
    params.update(_complete(robot, notes))
    if law.projector != "kinematic":
        changes.append(
            f"null-space projector: {law.projector} -> kinematic (damped pseudo-inverse "
            f"lambda = {PINV_DAMPING}); the null-space torque differs"
        )
    return params, changes, notes


def _complete(robot, notes: list[str]) -> dict:
    """``joints`` and ``end_effector`` from the robot's ROS names, where robot.yaml has them."""
    out: dict = {}
    names = getattr(robot, "ros_joint_names", None)
    frame = getattr(robot, "ros_ee_frame", None)
    if names:
        out["joints"] = list(names)
    if frame:
        out["end_effector"] = frame
    missing = [k for k, v in (("joints", names), ("end_effector", frame)) if not v]
    if missing:
        notes.append(
            f"{' and '.join(missing)} not written (robot.yaml has no ros_joint_names / "
            "ros_ee_frame): merge this file with the robot's controller configuration, or pass "
            "--joint-names / --ee-frame"
        )
    return out


def options_to_params(options: dict, projector: str | None = None) -> tuple[dict, list[str]]:
    out: dict = {}
    changes: list[str] = []
    for key, value in options.items():
        if value is None:
            continue
        if key == "max_delta_tau_Nm":
            out["delta_tau_max"] = f32(value)
        elif (key, value) in (("nullspace_projector", "kinematic"), ("pinv_damping", PINV_DAMPING)):
            continue  # fixed in this controller
        else:
            changes.append(
                f"option {key} = {value!r} has no cartesian_impedance_controller parameter; dropped"
            )
    return out, changes


def from_params(params: dict, robot, where: str):
    from ..law.gains import Gains

    k = np.array([number(params, key, where) for key in STIFFNESS_KEYS])
    for key, v in zip(STIFFNESS_KEYS, k, strict=True):
        if v <= 0:
            raise ConfigError(f"{where}: '{key}' must be > 0 N/m | Nm/rad, got {v:g}")
    f = np.array([number(params, key, where, default=1.0) for key in DAMPING_KEYS])
    for key, v in zip(DAMPING_KEYS, f, strict=True):
        if v <= 0:
            raise ConfigError(f"{where}: '{key}' must be > 0 (a factor on 2 sqrt(K)), got {v:g}")
    kn = number(params, "stiffness.nullspace_stiffness", where)
    fn = number(params, "damping.nullspace_damping", where, default=1.0)
    for key, v in (("stiffness.nullspace_stiffness", kn), ("damping.nullspace_damping", fn)):
        if v < 0:
            raise ConfigError(f"{where}: '{key}' must be >= 0, got {v:g}")
    gains = Gains.diagonal(
        robot.n,
        translational=k[:3].tolist(),
        rotational=k[3:].tolist(),
        nullspace=kn,
        damping_ratio=f.tolist(),
        null_damping_ratio=fn,
        task_damping="unit_mass",
        null_damping="unit_mass",
        dtype=robot.dtype,
    )
    options = {}
    if "delta_tau_max" in params:
        options["max_delta_tau_Nm"] = number(params, "delta_tau_max", where)
    return gains, options


def stiffness_limits(robot) -> dict[str, tuple[tuple[float, float], tuple[str, str]]]:
    """Effective (low, high) of the tunable stiffnesses, with the source of each side."""
    src = "cartesian_impedance_controller parameter"
    return {
        "translational": narrow((0.0, 2000.0), src, robot, "translational"),
        "rotational": narrow((0.0, 300.0), src, robot, "rotational"),
        "nullspace": narrow((0.0, 50.0), src, robot, "nullspace"),
    }


def limits(robot) -> dict[str, tuple]:
    out: dict[str, tuple] = {p.key: (p.lo, p.hi, "cartesian_impedance_controller") for p in PARAMS}
    eff = stiffness_limits(robot)
    for keys, kind in (
        (STIFFNESS_KEYS[:3], "translational"),
        (STIFFNESS_KEYS[3:], "rotational"),
        (("stiffness.nullspace_stiffness",), "nullspace"),
    ):
        (lo, hi), src = eff[kind]
        for key in keys:
            out[key] = (lo, hi, src)
    return out


def range_values(params: dict, robot) -> dict[str, float]:
    return {p.key: params[p.key] for p in PARAMS if p.key in params}


def apply_range_values(params: dict, values: dict[str, float], robot) -> dict:
    return {**params, **values}
