"""Gains as our law applies them, at one posture: the common ground of every conversion.

:func:`law_at_posture` turns canonical gains (of nsi_jax's default law, or of a robot-side
family) into :class:`LawAtPosture`: stiffness on the axis-angle error and absolute damping
matrices evaluated at a stated posture (the robot's ``q0`` unless given). Each format's
``from_law`` maps that to its own representation and says what it could not keep.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .common import absolute_damping, posture_matrices, task_inertia

# Orientation-error stiffness factor of each family relative to the axis-angle error
# (franka_ros2 uses the quaternion vector part ≈ θ/2: K acts like K/2 on the angle).
ROTATION_FACTOR = {"franka_ros2": 0.5, "crisp": 1.0, "cartesian_impedance_controller": 1.0}
DEFAULT_PROJECTOR = {
    None: "dynamic",  # nsi_jax's ControllerConfig default
    "franka_ros2": "kinematic",
    "crisp": "kinematic",
    "cartesian_impedance_controller": "kinematic",
}


@dataclasses.dataclass(frozen=True)
class LawAtPosture:
    """Attributes:
    K_task: (6, 6) stiffness on the axis-angle error [N/m | Nm/rad].
    D_task: (6, 6) absolute damping at ``posture`` [N s/m | Nm s/rad].
    K_null, D_null: (n, n) [Nm/rad], [Nm s/rad] (D_null at ``posture``).
    projector: "dynamic" | "kinematic" | "none".
    posture: (n,) [rad] where inertia-relative damping was evaluated.
    posture_dependent: True if any damping was inertia-relative (the numbers hold at
      ``posture`` only).
    source: "nsi_jax" or the family the gains came from.
    """

    K_task: np.ndarray
    D_task: np.ndarray
    K_null: np.ndarray
    D_null: np.ndarray
    projector: str
    posture: np.ndarray
    posture_dependent: bool
    source: str


def law_at_posture(
    gains,
    robot,
    family: str | None = None,
    options: dict | None = None,
    posture: np.ndarray | None = None,
) -> LawAtPosture:
    """Evaluate ``gains`` (canonical, in ``family``'s convention; None = nsi_jax's default law:
    axis-angle error, dynamically consistent projector) at ``posture`` (default ``robot.q0``)."""
    q = np.asarray(robot.q0 if posture is None else posture, dtype=np.float64)
    K = np.asarray(gains.K_task, dtype=np.float64)
    Kn = np.asarray(gains.K_null, dtype=np.float64)
    need = "inertia" in (gains.task_damping, gains.null_damping)
    M = J = None
    if need:
        M, J = posture_matrices(robot, q)
    D = absolute_damping(K, gains.D_task, gains.task_damping, task_inertia(J, M) if need else None)
    Dn = absolute_damping(Kn, gains.D_null, gains.null_damping, M)
    f = ROTATION_FACTOR.get(family, 1.0)
    c = np.sqrt(np.array([1.0, 1.0, 1.0, f, f, f]))
    projector = (options or {}).get("nullspace_projector") or DEFAULT_PROJECTOR[family]
    return LawAtPosture(
        K_task=c[:, None] * K * c[None, :],
        D_task=D,
        K_null=Kn,
        D_null=Dn,
        projector=projector,
        posture=q,
        posture_dependent=need,
        source=family or "nsi_jax",
    )
