"""Targets of the impedance law: a desired end-effector pose (and its derivatives) plus the
null-space posture q_d0."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from ._mjx import mjx

if TYPE_CHECKING:
    from .robot import Robot


class Target(NamedTuple):
    """Desired state, world frame, twists linear first.

    Attributes:
      p_world_ee: (3,) desired end-effector position [m].
      R_world_ee: (3, 3) desired end-effector orientation.
      q_null: (n,) null-space posture q_d0 [rad | m].
      xdot_world_ee: (6,) desired twist ẋ_d [m/s, rad/s] (zeros for regulation).
      xddot_world_ee: (6,) desired acceleration ẍ_d [m/s², rad/s²].
    """

    p_world_ee: jax.Array
    R_world_ee: jax.Array
    q_null: jax.Array
    xdot_world_ee: jax.Array
    xddot_world_ee: jax.Array

    @staticmethod
    def hold(robot: Robot, q: jax.Array, q_null: jax.Array | None = None) -> Target:
        """Hold the end-effector pose at joint positions ``q`` (n,); null posture ``q`` unless
        ``q_null`` is given. Traceable."""
        q = jnp.asarray(q, robot.dtype)
        d = mjx.kinematics(robot.mjx_model, robot.data_template.replace(qpos=q))
        return Target.hold_from_kinematics(robot, d, q if q_null is None else q_null)

    @staticmethod
    def hold_from_kinematics(robot: Robot, data: mjx.Data, q_null: jax.Array) -> Target:
        """Hold the end-effector pose in ``data`` (kinematics stage run), null posture
        ``q_null`` (n,). Traceable."""
        z6 = jnp.zeros(6, robot.dtype)
        return Target(
            p_world_ee=data.site_xpos[robot.ee_site_id],
            R_world_ee=data.site_xmat[robot.ee_site_id].reshape(3, 3),
            q_null=jnp.asarray(q_null, robot.dtype),
            xdot_world_ee=z6,
            xddot_world_ee=z6,
        )
