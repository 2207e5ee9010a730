"""franka_ros2 Cartesian impedance example controller (FR3 / Panda).

Keys (``<controller>: ros__parameters:``): ``translational_stiffness`` [N/m],
``rotational_stiffness`` [Nm/rad], ``nullspace_stiffness`` [Nm/rad], all scalars. Source of the
key names and of the law: franka_ros ``franka_example_controllers/cfg/compliance_param.cfg``
(dynamic_reconfigure: defaults 200 / 20 / 0, ranges 0–400, 0–100, 0–100) and
``src/cartesian_impedance_example_controller.cpp`` (ROS 1 develop branch, 2023), which the
franka_ros2 ``franka_example_controllers`` port follows; the stored franka_ros2 port
(``cartesian_impedance_example_controller.cpp``, draft) declares no parameters of its own, so the
ROS 1 names are the documented ones. ``arm_id`` is passed through.

Law facts (same sources): damping derived ``2√K`` per axis (task) and ``2√K_ns`` (null space);
rotation error = vector part of the error quaternion (≈ θ/2 · axis, so the exported
rotational stiffness is 2× ours for the same small-angle stiffness); kinematic null-space
projector ``I − Jᵀ (Jᵀ)⁺`` with a damped pseudo-inverse (λ = 0.2); torque-rate clamp 1 Nm per
step; the robot adds gravity itself.

Ranges checked on export: translational 10–3000 N/m and rotational 1–300 Nm/rad (Franka's
built-in Cartesian impedance limits, shared/design/robot_side.md), null space 0–100 (the
franka_ros range), each narrowed by the robot's ``gain_bounds``; both apply to the numbers in
the file (so to the quaternion-error rotational stiffness, 2× ours).
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from .common import Param, compare_line, f32, number, offdiag_line, scalar_of

FAMILY = "franka_ros2"
DEFAULT_CONTROLLER_NAME = "cartesian_impedance_example_controller"
PARAMS = (
    Param("translational_stiffness", "N/m", 10.0, 3000.0, 200.0),
    Param("rotational_stiffness", "Nm/rad", 1.0, 300.0, 20.0),
    Param("nullspace_stiffness", "Nm/rad", 0.0, 100.0, 0.0),
)
GAIN_KEYS = tuple(p.key for p in PARAMS)
PASSTHROUGH = ("arm_id",)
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
    }
    return params, changes, notes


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
    from ..gains import Gains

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


def limits(robot) -> dict[str, tuple[float, float, str]]:
    """key -> (lo, hi, source) for export checks: this controller's ranges and the robot's."""
    out = {p.key: (p.lo, p.hi, "franka_ros2") for p in PARAMS}
    b = robot.gain_bounds
    for key, bound in (
        ("translational_stiffness", "translational_stiffness_N_per_m"),
        ("rotational_stiffness", "rotational_stiffness_Nm_per_rad"),
        ("nullspace_stiffness", "nullspace_stiffness_Nm_per_rad"),
    ):
        if bound in b:
            lo, hi = out[key][:2]
            rlo, rhi = b[bound]
            if rlo > lo or rhi < hi:
                out[key] = (max(lo, rlo), min(hi, rhi), f"{robot.name} robot.yaml gain_bounds")
    return out


def range_values(params: dict, robot) -> dict[str, float]:
    """The values :func:`limits` applies to."""
    return {k: params[k] for k in GAIN_KEYS}


def apply_range_values(params: dict, values: dict[str, float], robot) -> dict:
    return {**params, **values}
