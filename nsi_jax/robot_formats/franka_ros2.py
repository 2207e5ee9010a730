"""franka_ros2 Cartesian impedance example controller (FR3 / Panda).

Keys (``<controller>: ros__parameters:``): ``translational_stiffness`` [N/m],
``rotational_stiffness`` [Nm/rad], ``nullspace_stiffness`` [Nm/rad], all scalars, declared with
defaults 150 / 10 / 20 and no ranges (``auto_declare`` in ``on_init`` of
``franka_example_controllers/src/fr3/cartesian_impedance_example_controller.cpp``; the
parameter callback refuses a negative or non-finite value); ``robot_type``, ``arm_prefix`` and
``arm_id`` (strings, which name the joints ``<arm_prefix>_<robot_type>_joint<i>``) are passed
through. The stiffnesses are read in ``on_configure`` only.

Law facts (same source): damping derived ``2√K`` per axis (task) and ``2√K_ns`` (null space);
rotation error = vector part of the error quaternion (≈ θ/2 · axis, so the exported
rotational stiffness is 2× ours for the same small-angle stiffness); kinematic null-space
projector ``I − Jᵀ (Jᵀ)⁺`` with a damped pseudo-inverse (λ = 0.2); Coriolis added, no
torque-rate clamp; the robot adds gravity itself.

franka_ros (ROS 1): since 2018-11 the same quaternion-vector error, plus a 1 Nm per step
torque-rate clamp; its ``compliance_param.cfg`` has defaults 200 / 10 / 0.5 and ranges 0–400,
0–30, 0–100 (emulated with ``family_config("cartesian_impedance_controller", ...)``, see
:mod:`nsi_jax.files.families`).

Ranges checked on export: the controller has none, so the robot's ``gain_bounds`` apply (the
built-in Panda's 10–3000 N/m and 1–300 Nm/rad are the commonly quoted Franka limits, for which
no primary source was found; null space 0–100, the franka_ros range), to the numbers in the file
(so to the quaternion-error rotational stiffness, 2× ours).
"""

from __future__ import annotations

import math
import re

import numpy as np

from ..errors import ConfigError
from .common import Param, compare_line, f32, narrow, number, offdiag_line, scalar_of

FAMILY = "franka_ros2"
DEFAULT_CONTROLLER_NAME = "cartesian_impedance_example_controller"
PARAMS = (
    Param("translational_stiffness", "N/m", 0.0, math.inf, 150.0),
    Param("rotational_stiffness", "Nm/rad", 0.0, math.inf, 10.0),
    Param("nullspace_stiffness", "Nm/rad", 0.0, math.inf, 20.0),
)
GAIN_KEYS = tuple(p.key for p in PARAMS)
PASSTHROUGH = ("arm_id", "arm_prefix", "robot_type")
SECTIONS: set[str] = set()
ROBOTS = ("panda", "fr3")
PINV_DAMPING = 0.2


def known_keys(robot) -> set[str]:
    return {*GAIN_KEYS, *PASSTHROUGH}


def check_robot(robot) -> None:
    if robot.name not in ROBOTS or robot.n != 7:
        raise ConfigError(
            f"--format {FAMILY}: this controller runs on Franka arms ({', '.join(ROBOTS)}, 7 "
            f"joints), not on robot {robot.name!r} (n={robot.n}); choose --format crisp or "
            "cartesian_impedance_controller"
        )


def from_law(law, robot) -> tuple[dict, list[str], list[str]]:
    """``{key: value}`` of the three scalars for ``law`` (:class:`LawAtPosture`), the lossy
    changes and the exact convention notes."""
    changes: list[str] = []
    notes: list[str] = []
    K, D = law.K_task, law.D_task
    changes += offdiag_line(K, "task stiffness")
    kt, ch = scalar_of(np.diagonal(K)[:3], "translational stiffness", "N/m")
    changes += ch
    kr_aa, ch = scalar_of(np.diagonal(K)[3:], "rotational stiffness (axis-angle)", "Nm/rad")
    changes += ch
    kr = 2.0 * kr_aa
    if law.source != FAMILY:
        notes.append(
            f"rotational_stiffness = 2 x {kr_aa:.6g} Nm/rad = {kr:.6g}: franka_ros2's rotation "
            "error is the quaternion vector part (~ angle/2); same small-angle stiffness"
        )
    Kn = law.K_null
    changes += offdiag_line(Kn, "null-space stiffness")
    kn, ch = scalar_of(np.diagonal(Kn), "null-space stiffness", "Nm/rad")
    changes += ch
    # damping the controller derives, against the damping the gains asked for
    D_new = np.concatenate([np.full(3, 2 * np.sqrt(kt)), np.full(3, 2 * np.sqrt(kr))])
    changes += offdiag_line(D, "task damping")
    at = " at the conversion posture" if law.posture_dependent else ""
    changes += compare_line(
        f"task damping{at} (franka_ros2 derives 2 sqrt(K) per axis)",
        D_new,
        np.diagonal(D),
        "[N s/m, Nm s/rad]",
    )
    changes += offdiag_line(law.D_null, "null-space damping")
    changes += compare_line(
        f"null-space damping{at} (franka_ros2 derives 2 sqrt(K_ns))",
        np.full(robot.n, 2 * np.sqrt(kn)),
        np.diagonal(law.D_null),
        "Nm s/rad",
    )
    if law.projector != "kinematic":
        changes.append(
            f"null-space projector: {law.projector} -> kinematic (I - J^T pinv(J^T), damped "
            f"pseudo-inverse lambda = {PINV_DAMPING}); the null-space torque differs"
        )
    params = {
        "translational_stiffness": f32(kt),
        "rotational_stiffness": f32(kr),
        "nullspace_stiffness": f32(kn),
        **joint_naming(robot, notes),
    }
    return params, changes, notes


_JOINT_NAME = re.compile(r"^(?:(?P<prefix>.+)_)?(?P<type>[^_]+)_joint(?P<i>[0-9]+)$")


def joint_naming(robot, notes: list[str]) -> dict:
    """``robot_type`` and ``arm_prefix`` that make the controller's joint names
    ``<arm_prefix>_<robot_type>_joint<i>`` the robot's ROS names (robot.yaml
    ``ros_joint_names``); {} where robot.yaml has none."""
    names = getattr(robot, "ros_joint_names", None)
    if not names:
        return {}
    found = [_JOINT_NAME.match(n) for n in names]
    keys = {(m["prefix"] or "", m["type"]) for m in found if m}
    if (
        len(keys) != 1
        or not all(found)
        or [int(m["i"]) for m in found] != list(range(1, len(names) + 1))
    ):
        raise ConfigError(
            f"--format {FAMILY}: the controller names its joints "
            f"<arm_prefix>_<robot_type>_joint1..7; the robot's ROS joint names {list(names)} "
            "do not have that form"
        )
    ((prefix, rtype),) = keys
    return {"robot_type": rtype, "arm_prefix": prefix}


def options_to_params(options: dict, projector: str | None = None) -> tuple[dict, list[str]]:
    """franka_ros2 has none of the law options as parameters (fixed in the controller)."""
    changes = [
        f"option {k} = {v!r} is not a franka_ros2 parameter (fixed in the controller); dropped"
        for k, v in options.items()
        if v is not None and not (k == "pinv_damping" and v == PINV_DAMPING)
    ]
    return {}, changes


def from_params(params: dict, robot, where: str):
    """(Gains in franka_ros2's convention, options) from the flat parameters."""
    from ..law.gains import Gains

    v = {}
    for p in PARAMS:
        v[p.key] = number(params, p.key, where)
        if v[p.key] < 0 or (v[p.key] == 0 and p.key != "nullspace_stiffness"):
            rel = ">= 0" if p.key == "nullspace_stiffness" else "> 0"
            raise ConfigError(f"{where}: '{p.key}' must be {rel} {p.unit}, got {v[p.key]:g}")
    gains = Gains.diagonal(
        robot.n,
        translational=v["translational_stiffness"],
        rotational=v["rotational_stiffness"],
        nullspace=v["nullspace_stiffness"],
        damping_ratio=1.0,
        null_damping_ratio=1.0,
        task_damping="unit_mass",
        null_damping="unit_mass",
        dtype=robot.dtype,
    )
    return gains, {}


def stiffness_limits(robot) -> dict[str, tuple[tuple[float, float], tuple[str, str]]]:
    """Effective (low, high) of the tunable stiffnesses, with the source of each side (the
    controller refuses only negative values; the robot's gain_bounds narrow them)."""
    src = "franka_ros2 (>= 0)"
    return {k: narrow((0.0, math.inf), src, robot, k) for k in ("translational", "rotational",
                                                                  "nullspace")}  # fmt: skip


def limits(robot) -> dict[str, tuple]:
    """key -> (lo, hi, sources) for export checks: this controller's ranges and the robot's."""
    eff = stiffness_limits(robot)
    return {
        f"{kind}_stiffness": (*eff[kind][0], eff[kind][1])
        for kind in ("translational", "rotational", "nullspace")
    }


def range_values(params: dict, robot) -> dict[str, float]:
    """The values :func:`limits` applies to."""
    return {k: params[k] for k in GAIN_KEYS}


def apply_range_values(params: dict, values: dict[str, float], robot) -> dict:
    return {**params, **values}
