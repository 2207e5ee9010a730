"""Closed-loop simulation with per-step records: controller → physics, as a ``lax.scan`` over
control steps.

Written for one episode; batch with ``jax.vmap``. The controller sees the true state and the
model it is given; :mod:`nsi_jax.simulation.loop` (the episode engine's loop) adds what an
episode does to the sensors and the plant and keeps metrics instead of records. Both step the
plant the same way: ``physics.prepare``, the controller, ``physics.advance``.

Time-varying inputs are pure functions of the step index traced into the scan:
``target_fn(k) -> Target`` and ``xfrc_fn(k, data) -> (nbody, 6)`` world-frame wrenches
``[force N, torque Nm]`` at each body's centre of mass (MuJoCo's ``xfrc_applied``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..law import rotations
from ..law.controller import ControllerConfig, ControllerState, control
from ..law.gains import Gains
from ..plant import physics
from ..plant._mjx import mjx
from ..plant.robot import Robot
from ..plant.target import Target


class StepRecord(NamedTuple):
    """What a rollout keeps per control step (never whole ``mjx.Data`` histories).

    Attributes:
      e_pos_world: (3,) end-effector position error p − p_d [m].
      e_rot_world: (3,) axis-angle rotation error log(R R_dᵀ) [rad].
      q: (n,) joint positions [rad | m]; qdot: (n,) joint velocities.
      tau: (n,) applied joint torque [Nm | N].
    """

    e_pos_world: jax.Array
    e_rot_world: jax.Array
    q: jax.Array
    qdot: jax.Array
    tau: jax.Array


def default_record(robot: Robot, data: mjx.Data, target: Target, tau: jax.Array) -> StepRecord:
    p = data.site_xpos[robot.ee_site_id]
    R = data.site_xmat[robot.ee_site_id].reshape(3, 3)
    return StepRecord(
        e_pos_world=p - target.p_world_ee,
        e_rot_world=rotations.rotation_error_axis_angle(R, target.R_world_ee),
        q=data.qpos,
        qdot=data.qvel,
        tau=tau,
    )


def rollout(
    robot: Robot,
    gains: Gains,
    q_init: jax.Array,
    steps: int,
    target_fn: Callable[[jax.Array], Target],
    xfrc_fn: Callable[[jax.Array, mjx.Data], jax.Array] | None = None,
    config: ControllerConfig = ControllerConfig(),
    qdot_init: jax.Array | None = None,
    model: mjx.Model | None = None,
    record: Callable[..., object] = default_record,
) -> tuple[mjx.Data, object]:
    """Simulate ``steps`` control steps (one physics step each) of the closed loop.

    Args:
      robot: the robot (static). gains: pytree. q_init, qdot_init: (n,) initial state.
      steps: number of control steps (static). target_fn: step index → Target.
      xfrc_fn: (step index, data after the position stage) → (nbody, 6) body wrenches.
      config: controller options (static). model: model override (payload randomization).
      record: (robot, data, target, tau) → pytree kept per step.

    Returns:
      (final mjx.Data, stacked records with a leading time axis).
    """
    m = robot.mjx_model if model is None else model
    q_init = jnp.asarray(q_init, robot.dtype)
    qdot_init = jnp.zeros_like(q_init) if qdot_init is None else jnp.asarray(qdot_init)
    d0 = robot.data_template.replace(qpos=q_init, qvel=qdot_init.astype(robot.dtype))
    s0 = ControllerState.zeros(robot)

    def body(carry, k):
        d, s = carry
        d = physics.prepare(m, d)
        target = target_fn(k)
        tau, s = control(robot, d, gains, target, s, config, model=m, step=k)
        xfrc = None if xfrc_fn is None else xfrc_fn(k, d)
        rec = record(robot, d, target, tau)
        d = physics.advance(m, d, tau, xfrc)
        return (d, s), rec

    (d, _), recs = jax.lax.scan(body, (d0, s0), jnp.arange(steps))
    return d, recs
