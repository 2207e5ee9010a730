"""One physics step split around the controller, so the controller sees the current state.

``mjx.step`` runs the position and velocity stages and then integrates; a controller needs those
stages' results (M, J, bias) for the state it is about to act on. :func:`prepare` runs them,
the controller reads ``data``, and :func:`finish` applies the joint torque and integrates,
reusing those stages instead of running them twice. Same order of stages as ``mjx.forward``
(sensor stages are skipped: nsi_jax models have no sensors).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from ._mjx import mjx

if TYPE_CHECKING:
    from .robot import Robot


def prepare(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Position and velocity stages at the state ``(data.qpos, data.qvel)``."""
    return mjx.fwd_velocity(model, mjx.fwd_position(model, data))


def finish(
    model: mjx.Model, data: mjx.Data, tau: jax.Array, xfrc_world: jax.Array | None = None
) -> mjx.Data:
    """Apply joint torque ``tau`` (n,) [Nm | N] (and optional body wrenches ``xfrc_world``
    (nbody, 6) [N, Nm], world frame, at each body's COM) and integrate one timestep.

    ``data`` must come from :func:`prepare` at the current state.
    """
    data = data.replace(qfrc_applied=tau)
    if xfrc_world is not None:
        data = data.replace(xfrc_applied=xfrc_world)
    data = mjx.fwd_actuation(model, data)
    data = mjx.fwd_acceleration(model, data)
    if data._impl.efc_J.size == 0:
        data = data.replace(qacc=data.qacc_smooth)
    else:
        data = mjx.solve(model, data)
    integrator = mjx.IntegratorType(int(model.opt.integrator))
    if integrator == mjx.IntegratorType.EULER:
        return mjx.euler(model, data)
    if integrator == mjx.IntegratorType.RK4:
        raise NotImplementedError("RK4 re-runs the controller-free forward; use implicitfast")
    return mjx.implicit(model, data)


def advance(
    model: mjx.Model,
    data: mjx.Data,
    tau: jax.Array,
    xfrc_world: jax.Array | None = None,
    substeps: int = 1,
) -> mjx.Data:
    """``substeps`` physics steps holding ``tau`` and ``xfrc_world`` (see :func:`finish`): the
    plant's side of one control step. ``data`` must come from :func:`prepare`."""
    data = finish(model, data, tau, xfrc_world)
    for _ in range(substeps - 1):
        data = finish(model, prepare(model, data), tau, xfrc_world)
    return data


def ee_wrench_to_xfrc(
    robot: Robot, data: mjx.Data, wrench_world: jax.Array, body_id: int | None = None
) -> jax.Array:
    """(nbody, 6) ``xfrc_applied`` equal to a wrench [F (N), M (Nm)] acting at the end-effector
    site (MuJoCo applies xfrc at the body COM, so the moment is shifted by (p_site − com) × F)."""
    body = robot.ee_body_id if body_id is None else body_id
    f, m = wrench_world[:3], wrench_world[3:]
    lever = data.site_xpos[robot.ee_site_id] - data.xipos[body]
    xfrc = jnp.zeros((robot.mj_model.nbody, 6), data.qpos.dtype)
    return xfrc.at[body].set(jnp.concatenate([f, m + jnp.cross(lever, f)]))
