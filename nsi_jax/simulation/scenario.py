"""What an episode does to the plant and to the controller's sensors: the scenario's meaning.

An :class:`~nsi_jax.simulation.episodes.EpisodeSpec` says what is randomized; the sampled
:class:`~nsi_jax.simulation.episodes.Episodes` hold one draw. This module turns a draw into
what the closed loop (:mod:`nsi_jax.simulation.loop`) sees at each control step:

- the plant: payload at the flange body, scaled joint damping, physics timestep
  (:func:`plant_model`); joint friction (:func:`plant_torque`); the torque delay line
  (:func:`delayed`); pushes and the sustained end-effector wrench (:func:`external_xfrc`);
- the sensors: noisy joint measurements, to first order (:func:`measured_terms`);
- the task: the target pose and its analytic derivatives (:func:`target_at`).

What the spec switches off is decided statically (from the spec, not the draw), so that it is
not computed at all.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..law import rotations
from ..plant import physics
from ..plant._mjx import mjx
from ..plant.dynamics import Terms
from ..plant.robot import Robot
from ..plant.target import Target
from .episodes import Episodes, EpisodeSpec


def plant_model(robot: Robot, spec: EpisodeSpec, ep: Episodes) -> mjx.Model:
    """The simulated plant of one episode: payload (point mass at the flange body, inertia
    updated on the diagonal of the body's inertia frame — an approximation that ignores
    ``body_iquat``), scaled joint damping, physics timestep control_dt / substeps.

    Static: a randomization the spec switches off (payload mass range [0, 0], damping scale
    range [1, 1]) leaves those fields the nominal model's constants, so that under ``vmap``
    the plant's masses, inertias and damping are not per-episode arrays.
    """
    m = robot.mjx_model
    dt = spec.timing.control_dt_s / spec.timing.substeps
    m = m.replace(opt=m.opt.replace(timestep=jnp.asarray(dt, m.opt.timestep.dtype)))
    if spec.randomization.payload_on:
        m = _with_payload(m, robot.ee_body_id, ep.payload_mass, ep.payload_com)
    if spec.randomization.damping_scaled:
        m = m.replace(dof_damping=m.dof_damping * ep.damping_scale)
    return m


def _with_payload(m: mjx.Model, b: int, mp: jax.Array, cp: jax.Array) -> mjx.Model:
    """Body ``b`` carrying a point mass ``mp`` [kg] at ``cp`` (its frame) [m]."""
    m0, c0 = m.body_mass[b], m.body_ipos[b]
    mt = m0 + mp
    c = (m0 * c0 + mp * cp) / mt

    def point_inertia(mass, r):
        return mass * (jnp.sum(r * r) - r * r)

    inertia = m.body_inertia[b] + point_inertia(m0, c0 - c) + point_inertia(mp, cp - c)
    return m.replace(
        body_mass=m.body_mass.at[b].set(mt),
        body_ipos=m.body_ipos.at[b].set(c),
        body_inertia=m.body_inertia.at[b].set(inertia),
    )


def target_at(spec: EpisodeSpec, pose0: Target, ep: Episodes, step: jax.Array) -> Target:
    """Target at control step ``step`` for the spec's trajectory kind (analytic ẋ_d, ẍ_d)."""
    t = step * spec.timing.control_dt_s
    dtype = pose0.p_world_ee.dtype
    z3 = jnp.zeros(3, dtype)
    kind = spec.target.kind
    if kind == "hold":
        return pose0
    if kind == "min_jerk":
        T = spec.target.move_time_s
        s = jnp.clip(t / T, 0.0, 1.0)
        pos = 10 * s**3 - 15 * s**4 + 6 * s**5
        vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        acc = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        off = ep.goal_offset_world
        p, v, a = pose0.p_world_ee + pos * off, vel * off, acc * off
    else:  # circle in the world xy plane through the start point
        r, w = spec.target.radius_m, 2 * jnp.pi * spec.target.frequency_hz
        c, s = jnp.cos(w * t), jnp.sin(w * t)
        p = pose0.p_world_ee + r * jnp.stack([c - 1.0, s, 0.0 * s])
        v = r * w * jnp.stack([-s, c, 0.0 * s])
        a = -r * w * w * jnp.stack([c, s, 0.0 * s])
    return pose0._replace(
        p_world_ee=p.astype(dtype),
        xdot_world_ee=jnp.concatenate([v, z3]).astype(dtype),
        xddot_world_ee=jnp.concatenate([a, z3]).astype(dtype),
    )


def push_xfrc(spec: EpisodeSpec, nbody: int, ep: Episodes, step: jax.Array) -> jax.Array:
    """(nbody, 6) push forces at ``step`` (half-sine or rectangular pulses, at body COMs)."""
    dtype = ep.push_force_world.dtype
    rel = (step - ep.push_onset).astype(dtype)
    active = (rel >= 0) & (rel < ep.push_steps)
    if spec.pushes.shape == "half_sine":
        shape = jnp.sin(jnp.pi * (rel + 0.5) / ep.push_steps)
    else:
        shape = jnp.ones_like(rel)
    f = jnp.where(active, shape, 0.0)[:, None] * ep.push_force_world  # (k, 3)
    # one-hot sum instead of a scatter (elementwise under vmap)
    onehot = (ep.push_body[:, None] == jnp.arange(nbody)[None, :]).astype(dtype)  # (k, nbody)
    force = jnp.sum(onehot[:, :, None] * f[:, None, :], axis=0)  # (nbody, 3)
    return jnp.concatenate([force, jnp.zeros_like(force)], axis=1)


def measured_terms(t: Terms, ep: Episodes, spec: EpisodeSpec, step: jax.Array) -> Terms:
    """The terms as the controller's sensors give them at ``step``: joint noise δq [rad],
    δq̇ [rad/s] entering to first order (p + J_p δq, exp([J_ω δq]×) R, q̇ + δq̇); ``t`` itself
    when the spec has no noise (static)."""
    s = spec.sensing
    if s.q_noise_rad == 0 and s.qdot_noise_rad_s == 0:
        return t
    n = t.q.shape[0]
    k1, k2 = jax.random.split(jax.random.fold_in(ep.noise_key, step))
    dq = s.q_noise_rad * jax.random.normal(k1, (n,), t.q.dtype)
    dqd = s.qdot_noise_rad_s * jax.random.normal(k2, (n,), t.q.dtype)
    dx = t.J @ dq
    qdot = t.qdot + dqd
    return t._replace(
        q=t.q + dq,
        qdot=qdot,
        p_world_ee=t.p_world_ee + dx[:3],
        R_world_ee=rotations.matrix_from_axis_angle(dx[3:]) @ t.R_world_ee,
        xdot_world_ee=t.J @ qdot,
    )


def delay_slots(spec: EpisodeSpec) -> int:
    """Length of the torque delay line: the spec's largest delay + 1 [steps]."""
    return spec.sensing.delay_steps[1] + 1


def delayed(
    buf: jax.Array, tau: jax.Array, ep: Episodes, step: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(new delay line, the torque the plant gets at ``step``): ``tau`` enters the line (L, n)
    and the command of ``ep.delay`` steps ago leaves it; without delays (L = 1), ``tau``."""
    slots = buf.shape[0]
    if slots > 1:
        buf = buf.at[step % slots].set(tau)
        return buf, buf[(step - ep.delay) % slots]
    return buf, tau


FRICTION_VELOCITY_RAD_S = 0.01  # the smooth Coulomb sign: tanh(q̇ / 0.01 rad/s)


def coulomb_friction(friction_Nm: jax.Array, qdot: jax.Array) -> jax.Array:
    """(n,) joint friction torque [Nm] opposing ``qdot``: a Coulomb term with a smooth sign."""
    return friction_Nm * jnp.tanh(qdot / FRICTION_VELOCITY_RAD_S)


def plant_torque(spec: EpisodeSpec, ep: Episodes, tau: jax.Array, qdot: jax.Array) -> jax.Array:
    """The joint torque [Nm] the plant feels: ``tau`` less the episode's joint friction
    (:func:`coulomb_friction`) where the spec randomizes it."""
    if spec.randomization.friction_on:
        return tau - coulomb_friction(ep.friction_Nm, qdot)
    return tau


def external_xfrc(
    robot: Robot, spec: EpisodeSpec, d: mjx.Data, ep: Episodes, step: jax.Array
) -> jax.Array:
    """(nbody, 6) world-frame body wrenches at ``step``: the pushes, plus the sustained
    end-effector wrench where the spec has one (static)."""
    xfrc = push_xfrc(spec, robot.mj_model.nbody, ep, step)
    if any(v != 0 for v in spec.wrench.force_N + spec.wrench.torque_Nm):
        xfrc = xfrc + physics.ee_wrench_to_xfrc(robot, d, ep.wrench_world)
    return xfrc
