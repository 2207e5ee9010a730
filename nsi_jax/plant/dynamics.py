"""Rigid-body terms of ``M(q) q̈ + C(q, q̇) q̇ + g(q) = τ + τ_ext`` read from MJX data.

Everything here is pure and written for one unbatched arm; batch with ``jax.vmap``.
Frames: world frame for positions, rotations, Jacobians and twists. Twists and Jacobian rows are
ordered linear first, then angular: ``ẋ = [v_world_ee (m/s), ω_world_ee (rad/s)]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._mjx import mjx
from .robot import Robot


class Terms(NamedTuple):
    """Dynamics and kinematics of one arm at one state. n = number of joints.

    Attributes:
      q: (n,) joint positions [rad | m].
      qdot: (n,) joint velocities [rad/s | m/s].
      M: (n, n) joint-space inertia [kg m² | kg], symmetric positive definite.
      J: (6, n) end-effector site Jacobian, world frame, rows linear then angular.
      g: (n,) generalized gravity force [Nm | N] (what must be added to hold the arm still).
      c: (n,) Coriolis/centrifugal force C(q, q̇) q̇ [Nm | N] (MuJoCo: ``qfrc_bias - g``).
      p_world_ee: (3,) end-effector site position [m].
      R_world_ee: (3, 3) end-effector site orientation (columns: site axes in world).
      xdot_world_ee: (6,) end-effector twist ``J q̇`` [m/s, rad/s].
      Jdot: (6, n) time derivative of J along q̇; zeros when not requested.
      Jdot_qdot: (6,) ``J̇ q̇`` [m/s², rad/s²]; zeros when not requested.
    """

    q: jax.Array
    qdot: jax.Array
    M: jax.Array
    J: jax.Array
    g: jax.Array
    c: jax.Array
    p_world_ee: jax.Array
    R_world_ee: jax.Array
    xdot_world_ee: jax.Array
    Jdot: jax.Array
    Jdot_qdot: jax.Array


def make_state(
    robot: Robot, q: jax.Array, qdot: jax.Array, model: mjx.Model | None = None
) -> mjx.Data:
    """``mjx.Data`` at (q, q̇) with the position and velocity stages run.

    Args:
      robot: the robot.
      q: (n,) joint positions; qdot: (n,) joint velocities.
      model: an ``mjx.Model`` to use instead of ``robot.mjx_model`` (e.g. with a payload).
    """
    m = robot.mjx_model if model is None else model
    d = robot.data_template.replace(
        qpos=jnp.asarray(q, robot.dtype), qvel=jnp.asarray(qdot, robot.dtype)
    )
    d = mjx.fwd_position(m, d)
    return mjx.fwd_velocity(m, d)


def site_jacobian(robot: Robot, model: mjx.Model, data: mjx.Data) -> jax.Array:
    """(6, n) Jacobian of the end-effector site, world frame, linear rows first.

    Needs the position stage (``cdof``, ``subtree_com``, ``site_xpos``) in ``data``.
    """
    jacp, jacr = mjx.jac(model, data, data.site_xpos[robot.ee_site_id], robot.ee_body_id)
    return jnp.concatenate([jacp.T, jacr.T], axis=0)


def gravity_torque(
    robot: Robot, model: mjx.Model, data: mjx.Data, body_ipos: jax.Array | None = None
) -> jax.Array:
    """(n,) generalized gravity force g(q), closed form for chains of hinge and slide joints.

    For the joint of dof j with world axis a_j through the anchor x_j, the bodies at and below
    it have mass m_j (traced from ``model.body_mass``, so payload changes are seen) and centre of
    mass c_j; with gravity γ: hinge ``g_j = -(a_j × (c_j - x_j)) · (m_j γ)``, slide
    ``g_j = -a_j · (m_j γ)``. Equals MuJoCo's ``qfrc_bias`` at q̇ = 0 without a second RNE pass.
    Needs the position stage. Ignores ``body_gravcomp`` (not used by nsi_jax models).

    ``body_ipos`` (nbody, 3): body COM offsets to use instead of the ones the data was computed
    with — with ``model`` the nominal model this gives the gravity the controller *believes*
    in when the simulated plant carries an unknown payload.
    """
    S = jnp.asarray(robot.subtree_matrix, model.body_mass.dtype)
    if body_ipos is None:
        xipos = data.xipos
    else:
        xipos = data.xpos + jnp.einsum("bij,bj->bi", data.xmat, body_ipos)
    subtree_mass = S @ model.body_mass  # (nbody,)
    subtree_com = (S @ (model.body_mass[:, None] * xipos)) / jnp.maximum(subtree_mass, 1e-12)[
        :, None
    ]
    bodies = np.asarray(robot.dof_body, np.int32)
    jnt = np.asarray(model.dof_jntid, np.int32)
    axis = data.xaxis[jnt]  # (n, 3)
    anchor = data.xanchor[jnt]  # (n, 3)
    com = subtree_com[bodies]  # (n, 3)
    weight = subtree_mass[bodies][:, None] * model.opt.gravity[None, :]  # (n, 3) [N]
    lever = jnp.cross(axis, com - anchor)
    hinge = -jnp.sum(lever * weight, axis=-1)
    slide = -jnp.sum(axis * weight, axis=-1)
    return jnp.where(jnp.asarray(robot.dof_is_hinge), hinge, slide)


def _jacobian_at(robot: Robot, model: mjx.Model, q: jax.Array) -> jax.Array:
    d = robot.data_template.replace(qpos=q)
    d = mjx.kinematics(model, d)
    d = mjx.com_pos(model, d)
    return site_jacobian(robot, model, d)


def jacobian_dot(robot: Robot, model: mjx.Model, q: jax.Array, qdot: jax.Array) -> jax.Array:
    """(6, n) ``J̇``: directional derivative of J(q) along q̇ (``jax.jvp``)."""
    _, dJ = jax.jvp(lambda qq: _jacobian_at(robot, model, qq), (q,), (qdot,))
    return dJ


def terms(
    robot: Robot,
    data: mjx.Data,
    model: mjx.Model | None = None,
    with_jdot: bool = True,
    g: jax.Array | None = None,
) -> Terms:
    """Rigid-body terms at the state in ``data`` (position and velocity stages already run).

    Args:
      robot: the robot (static).
      data: ``mjx.Data`` after ``mjx.fwd_position`` and ``mjx.fwd_velocity`` (see
        :func:`make_state`; ``mjx.forward`` also works).
      model: model override (batched payload models), defaults to ``robot.mjx_model``.
      with_jdot: compute ``J̇ q̇`` (one extra forward-mode kinematics pass); only trajectory
        feedforward needs it. Static.
      g: (n,) gravity force to report instead of the model's, e.g. the nominal gravity a
        controller compensates while the plant carries an unknown payload. ``c`` is then
        ``qfrc_bias - g`` (the plant's bias minus that gravity), not the plant's C q̇.
    """
    m = robot.mjx_model if model is None else model
    M = mjx.full_m(m, data)
    J = site_jacobian(robot, m, data)
    if g is None:
        g = gravity_torque(robot, m, data)
    qdot = data.qvel
    if with_jdot:
        Jdot = jacobian_dot(robot, m, data.qpos, qdot)
    else:
        Jdot = jnp.zeros_like(J)
    return Terms(
        q=data.qpos,
        qdot=qdot,
        M=M,
        J=J,
        g=g,
        c=data.qfrc_bias - g,
        p_world_ee=data.site_xpos[robot.ee_site_id],
        R_world_ee=data.site_xmat[robot.ee_site_id].reshape(3, 3),
        xdot_world_ee=J @ qdot,
        Jdot=Jdot,
        Jdot_qdot=Jdot @ qdot,
    )


def coriolis_times(
    robot: Robot, data: mjx.Data, v: jax.Array, model: mjx.Model | None = None
) -> jax.Array:
    """(n,) ``C(q, q̇) v`` for a vector v other than q̇, Christoffel form (C_ij = Σ_k Γ_ijk q̇_k).

    ``C(q, q̇) v = ¼ [h(q̇ + v) − h(q̇ − v)]`` with ``h(u) = C(q, u) u`` from two velocity-only
    RNE passes (gravity cancels in the difference). This C keeps ``Ṁ − 2C`` skew-symmetric.
    Needs the position stage in ``data``.
    """
    m = robot.mjx_model if model is None else model

    def bias(u):
        d = mjx.com_vel(m, data.replace(qvel=u))
        return mjx.rne(m, d).qfrc_bias

    return 0.25 * (bias(data.qvel + v) - bias(data.qvel - v))
