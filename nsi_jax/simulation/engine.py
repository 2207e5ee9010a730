"""The batched episode engine: thousands of vmapped disturbance episodes, in chunks, sharded.

``simulate(robot, gains, spec, key, n_episodes)`` samples the episodes (deterministic per
episode index), runs them in fixed-size chunks of ``jit(vmap(episode))`` (one compile; the last
chunk is padded), shards each chunk's episode axis over ``jax.devices()`` with a
``NamedSharding``, and returns per-episode metrics plus a decimated error envelope. Nothing
per step is kept but that envelope, so memory is bounded by the chunk size.

What the controller sees vs the plant: the plant carries the sampled payload, damping and
friction; the controller uses the nominal gravity model (the payload is unknown to it), reads
M and J at the true state, and gets measurements delayed and noisy as specified (noise enters
to first order: p_meas = p + J_p δq, R_meas = exp([J_ω δq]×) R, q̇_meas = q̇ + δq̇).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..errors import ConfigError
from ..law import linalg as la
from ..law import nullspace, rotations
from ..law.controller import (
    ControllerConfig,
    ControllerState,
    joint_velocity_for_feedforward,
    law,
    rate_limit_step,
)
from ..law.gains import Gains
from ..plant import physics
from ..plant._mjx import mjx
from ..plant.dynamics import coriolis_times, gravity_torque, terms
from ..plant.robot import Robot
from ..plant.target import Target
from ..runtime import cache, distributed
from ..runtime.program_cache import CachedProgram, program_jit, register_tree_class, robot_digest
from . import metrics
from .episodes import Episodes, EpisodeSpec, default_push_bodies, push_body_ids, sampler
from .sim import ee_wrench_to_xfrc

Remat = Literal["none", "step", "window"]
REMAT_MODES: tuple[str, ...] = ("none", "step", "window")


@register_tree_class  # the output of the stored episode programs
class EpisodeOutput(NamedTuple):
    """Per-episode result: metrics and the decimated envelope.

    envelope: (T_dec, 2) max |e_p| [m] and max |e_R| [rad] over each decimation window.
    """

    metrics: metrics.EpisodeMetrics
    envelope: jax.Array


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Host-side (numpy) results of :func:`simulate`."""

    metrics: metrics.EpisodeMetrics
    envelope: np.ndarray  # (episodes, T_dec, 2)
    envelope_dt_s: float
    episodes: Episodes
    push_body_names: tuple[str, ...]
    spec: EpisodeSpec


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


def _measured_terms(t, ep: Episodes, spec: EpisodeSpec, step):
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


def _null_error(J: jax.Array, dq: jax.Array) -> jax.Array:
    """Kinematic null-space component (I − J⁺J) dq [rad].

    One redundant DOF (r = 1): projection on the cofactor vector z (J z = 0), the same z the
    controller's default basis computes (shared by XLA); otherwise through J Jᵀ.
    """
    m, n = J.shape
    if n - m == 1:
        z = nullspace.basis_cofactor(J)[0]
        zz = la.dot(z, z)
        return z * (la.dot(z, dq) / jnp.where(zz > 0, zz, 1.0))
    JJt = la.matmul(J, J.T) + 1e-9 * jnp.eye(m, dtype=J.dtype)
    return dq - J.T @ la.spd_solve(JJt, J @ dq)


def _per_episode(tree, anchor: jax.Array, gains=None):
    """``tree`` unchanged, bit for bit, but computed from ``anchor`` (an array of the episode)
    and from ``gains``.

    Under ``vmap`` each leaf then carries the episode axis from the start. The initial carry
    of the time scans holds constants (the template's state fields, zeroed accumulators) that
    only become per-episode after one step; vmap's scan rule finds that out by batching the
    scan body again, and again for the nested window scans (Panda episode program, tracing
    7.7-8.2 -> 6.2-6.8 s in three alternating pairs; the compiled program is unchanged up to
    how its initial carry is broadcast: bit-identical results).

    Differentiated w.r.t. the gains, each floating leaf likewise has a tangent from the start,
    so jvp's scan rule does not find the carry's tangents nonzero only after one step and
    differentiate the body again (nor vmap over forward-mode directions batch it again). That
    tangent goes through the branch ``lax.select`` never picks: its value and the cotangent
    it hands back are exactly zero, even where a diverging episode's cotangent is not finite
    (the tests' short Panda tuning problem, two alternating pairs: tracing the reverse-mode
    gradient 29.6-31.3 -> 23.8-26.5 s, the forward-mode one over 26 parameters 32.5-33.0 ->
    19.5-22.4 s; the compiled programs give bit-identical results).
    """
    always = jnp.isnan(anchor.ravel()[0]) | True
    floats = [g for g in jax.tree.leaves(gains) if jnp.issubdtype(jnp.result_type(g), jnp.inexact)]
    zero = 0 * sum(jnp.ravel(g)[0] for g in floats) if floats else None

    def select(x):  # lax.select: jnp.where returns a zero-size operand as it is
        x = jnp.asarray(x)
        other = x
        if zero is not None and jnp.issubdtype(x.dtype, jnp.inexact):
            other = x + zero.astype(x.dtype)
        return jax.lax.select(jnp.broadcast_to(always, x.shape), x, other)

    return jax.tree.map(select, tree)


def episode_fn(
    robot: Robot,
    spec: EpisodeSpec,
    config: ControllerConfig,
    decimate: int,
    remat: Remat = "none",
) -> Callable[[Gains, Episodes], EpisodeOutput]:
    """The pure function simulating ONE episode (vmap it). Static: robot, spec, config.

    ``remat``, for reverse-mode gradients (see :data:`REMAT_MODES`):

    - "none": no ``jax.checkpoint`` (forward programs; reverse mode would keep every step's
      residuals: gigabytes);
    - "step": a checkpoint around each control step. The backward pass keeps one carry per
      step (:func:`carry_bytes` per episode and step: the physics state, controller state and
      accumulators) and evaluates each step twice in all. The cheapest gradient where its
      memory fits;
    - "window": checkpoints around each window of ``decimate`` steps and each step inside it:
      one carry per window, so ``decimate`` times less memory, at the cost of a third
      evaluation of each step.

    Measured in one process (Panda, default tuning problem, 26 gains): 64 episodes x 300
    steps, gradient 1.51 s ("window") vs 1.16 s ("step"), ratio to the forward 6.4x vs 4.9x,
    trace + compile 82 vs 68 s; 256 x 500: 6.72 vs 5.20 s (7.3x vs 5.6x). Checkpoint
    policies that also save dot or transcendental results cost more than they save (4.8x),
    keeping every residual costs most (7.8x).
    """
    if remat not in REMAT_MODES:
        raise ConfigError(f"remat: one of {REMAT_MODES}, got {remat!r}")
    T = spec.timing.steps
    n_outer = -(-T // decimate)
    max_delay = spec.sensing.delay_steps[1]
    L = max_delay + 1
    nbody = robot.mj_model.nbody
    dt = spec.timing.control_dt_s
    cfg = dataclasses.replace(
        config,
        saturate=spec.sensing.saturate,
        torque_rate_limit_Nm_per_s=spec.sensing.torque_rate_limit_Nm_per_s,
        control_dt_s=dt,
    )
    limits = jnp.asarray(robot.torque_limits, robot.dtype)
    nominal = robot.mjx_model
    k_push = spec.pushes.count

    def run(gains: Gains, ep: Episodes) -> EpisodeOutput:
        m = plant_model(robot, spec, ep)
        # every control step starts with physics.prepare, so the initial data needs only the
        # state; one kinematics pass gives the held pose and the initial gravity torque
        d0 = robot.data_template.replace(qpos=ep.q_init, qvel=jnp.zeros_like(ep.q_init))
        kin = mjx.kinematics(nominal, d0)
        pose0 = Target.hold_from_kinematics(robot, kin, ep.q_init)
        g0 = gravity_torque(robot, nominal, kin, body_ipos=nominal.body_ipos)
        onset = ep.push_onset
        later = jnp.where(onset[None, :] > onset[:, None], onset[None, :], T)
        window_end = jnp.min(later, axis=1) if k_push else jnp.zeros(0, jnp.int32)
        push_end = onset + ep.push_steps
        # static: what the spec switches off is not computed
        sustained = any(v != 0 for v in spec.wrench.force_N + spec.wrench.torque_Nm)
        friction_on = spec.randomization.friction_on
        payload_on = spec.randomization.payload_on

        max_step = rate_limit_step(cfg, dt)  # the robot's limiter, weighed in the metrics

        def control_step(carry, step):
            state, cs, buf, tau_prev, acc, bad, bad_step = carry
            valid = (step < T) & ~bad
            d = physics.prepare(m, robot.data_template.replace(**state))
            # the controller compensates the nominal gravity (the payload is unknown to it);
            # static: without a payload (mass range [0, 0], sampled as exactly 0) the plant's
            # body COMs in ``d`` are the nominal ones, so d.xipos serves
            ipos = nominal.body_ipos if payload_on else None
            g_nominal = gravity_torque(robot, nominal, d, body_ipos=ipos)
            t = terms(robot, d, model=m, with_jdot=cfg.feedforward, g=g_nominal)
            if cfg.coriolis_compensation and payload_on:
                # the controller's C(q, q̇) q̇ (robot-side families): the plant's bias force
                # minus the plant's gravity; Terms.c = qfrc_bias − g_nominal would also hand
                # the controller the payload's (unknown) gravity
                t = t._replace(c=d.qfrc_bias - gravity_torque(robot, m, d))
            tm = _measured_terms(t, ep, spec, step)
            target = target_at(spec, pose0, ep, step)
            C_times = None
            if cfg.feedforward:
                C_times = coriolis_times(
                    robot, d, joint_velocity_for_feedforward(tm, target, cfg), model=m
                )
            tau, cs_new = law(tm, gains, target, cfg, limits, cs, C_times, dt, step)
            if L > 1:
                buf = buf.at[step % L].set(tau)
                tau_applied = buf[(step - ep.delay) % L]
            else:
                tau_applied = tau
            tau_plant = tau_applied
            if friction_on:
                tau_plant = tau_plant - ep.friction_Nm * jnp.tanh(t.qdot / 0.01)
            xfrc = push_xfrc(spec, nbody, ep, step)
            if sustained:
                xfrc = xfrc + ee_wrench_to_xfrc(robot, d, ep.wrench_world)
            d_new = physics.finish(m, d, tau_plant, xfrc)
            for _ in range(spec.timing.substeps - 1):
                d_new = physics.finish(m, physics.prepare(m, d_new), tau_plant, xfrc)
            # metrics at the state the controller acted on
            e_p = t.p_world_ee - target.p_world_ee
            e_r = rotations.rotation_error_axis_angle(t.R_world_ee, target.R_world_ee)
            e_n = _null_error(t.J, t.q - ep.q_init)
            # divergence: non-finite state/torque or error beyond the threshold freezes the
            # episode; the step that went bad is not counted in the metrics
            finite = (
                jnp.all(jnp.isfinite(d_new.qpos))
                & jnp.all(jnp.isfinite(d_new.qvel))
                & jnp.all(jnp.isfinite(tau_applied))
            )
            # |e_p|, |e_R| in the form metrics.update uses (one computation after CSE)
            ep_norm, er_norm = (jnp.sqrt(la.dot(x, x) + 1e-30) for x in (e_p, e_r))
            now_bad = valid & (~finite | (ep_norm > spec.diverge_error_m))
            counted = valid & ~now_bad
            tau_m = jnp.where(counted, tau_applied, tau_prev)
            sat = jnp.any(jnp.abs(tau_m) >= limits * (1 - 1e-6))
            acc = metrics.update(
                acc,
                step,
                counted,
                e_p,
                e_r,
                e_n,
                tau_m,
                (tau_m - tau_prev) / dt,
                sat,
                spec.settle_band_m,
                onset,
                window_end,
                tau_commanded=tm.g + cs_new.tau_cmd if cfg.gravity_compensation else cs_new.tau_cmd,
                torque_limits=limits,
                dtau_requested=cs_new.dtau_requested,
                rate_limit_step_Nm=max_step,
            )
            bad_step = jnp.where(now_bad & (bad_step < 0), step, bad_step)
            keep = bad | now_bad | (step >= T)
            # only the state is carried (every other field of the data is recomputed from it
            # by prepare()); a frozen episode keeps its state
            state = jax.tree.map(lambda old, new: jnp.where(keep, old, new), state, _state(d_new))
            cs = jax.tree.map(lambda old, new: jnp.where(keep, old, new), cs, cs_new)
            env = jnp.where(counted, jnp.stack([ep_norm, er_norm]), 0.0)
            return (state, cs, buf, tau_m, acc, bad | now_bad, bad_step), env

        # "step": the backward pass recomputes each step from its carry; "window": it
        # recomputes a window keeping one carry per step, and each step from that. Both sit in
        # a scan body, which already keeps XLA from merging a recomputation with the forward
        # pass: no CSE barriers needed (prevent_cse=False, as jax.checkpoint's documentation
        # advises under scan)
        remat_fn = functools.partial(jax.checkpoint, prevent_cse=False)
        step_fn = control_step if remat == "none" else remat_fn(control_step)

        def window(carry, j):
            steps = j * decimate + jnp.arange(decimate, dtype=jnp.int32)
            carry, env = jax.lax.scan(step_fn, carry, steps)
            return carry, jnp.max(env, axis=0)

        if remat == "window":
            window = remat_fn(window)

        carry0 = _per_episode(_initial_carry(robot, spec, _state(d0), g0), ep.q_init, gains)
        carry, env = jax.lax.scan(window, carry0, jnp.arange(n_outer, dtype=jnp.int32))
        acc, bad, bad_step = carry[4], carry[5], carry[6]
        out = metrics.finalize(acc, dt, push_end, window_end, bad, bad_step, total_steps=T)
        return EpisodeOutput(metrics=out, envelope=env)

    return run


_STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time")


def _state(d: mjx.Data) -> dict[str, jax.Array]:
    """The fields of MJX data that one step carries to the next (the rest is recomputed)."""
    return {f: getattr(d, f) for f in _STATE_FIELDS}


def _initial_carry(robot: Robot, spec: EpisodeSpec, state, g0: jax.Array) -> tuple:
    """The time scans' carry: physics state, controller state, the torque delay line
    (max delay + 1, n), the last applied torque, the metric accumulators (one set per push),
    diverged flag and step."""
    return (
        state,
        ControllerState.zeros(robot),
        jnp.tile(g0, (spec.sensing.delay_steps[1] + 1, 1)),
        g0,
        metrics.init(robot.n, spec.pushes.count, robot.dtype),
        jnp.zeros((), bool),
        jnp.full((), -1, jnp.int32),
    )


def carry_bytes(robot: Robot, spec: EpisodeSpec) -> int:
    """Bytes of one episode's scan carry: what reverse mode with ``remat="step"`` keeps per
    step and episode."""
    g0 = jnp.zeros(robot.n, robot.dtype)
    carry = jax.eval_shape(lambda: _initial_carry(robot, spec, _state(robot.data_template), g0))
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carry)))


@functools.lru_cache(maxsize=16)
def compiled_batch(robot: Robot, spec: EpisodeSpec, config: ControllerConfig, decimate: int):
    """``jit(vmap(episode))`` taking (gains, episodes); cached per static configuration."""
    return program_jit(jax.vmap(episode_fn(robot, spec, config, decimate), in_axes=(None, 0)))


@functools.lru_cache(maxsize=16)
def batch_program(
    robot: Robot,
    spec: EpisodeSpec,
    config: ControllerConfig,
    decimate: int,
    directory: Path | None,
) -> CachedProgram:
    """:func:`compiled_batch` run through the serialized-program cache in ``directory``
    (None: traced in this process)."""
    key_parts = {
        "robot": robot_digest(robot),
        "spec": spec.to_dict(),
        "config": dataclasses.asdict(config),
        "decimate": decimate,
    }
    fn = compiled_batch(robot, spec, config, decimate)
    return CachedProgram(fn, f"episodes-{robot.name}", key_parts, directory)


@functools.lru_cache(maxsize=16)
def sample_program(robot: Robot, spec: EpisodeSpec, directory: Path | None) -> CachedProgram:
    """The episode sampler ``(key, indices) -> Episodes`` through the program cache."""
    key_parts = {"robot": robot_digest(robot), "spec": spec.to_dict()}
    return CachedProgram(sampler(spec, robot), f"sample-{robot.name}", key_parts, directory)


def episode_mesh(devices=None) -> Mesh | None:
    """The one-axis ("episodes") mesh over ``devices`` (default: all); None for one device."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devices), ("episodes",)) if len(devices) > 1 else None


def replicate(tree, mesh: Mesh | None):
    """``tree`` (e.g. gains, θ) on every device of ``mesh``: one placement whatever device the
    caller's arrays are on, so a program is compiled (and cached) once for it. With several
    processes, global arrays (:func:`nsi_jax.runtime.distributed.replicate`); no mesh: as it is."""
    if mesh is None:
        return tree
    if jax.process_count() > 1:
        return distributed.replicate(tree, mesh)
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


class EpisodeLayout(NamedTuple):
    """How a batch of ``batch`` episodes lies on the devices: ``padded`` episodes (the next
    multiple of the device count; the extra ones are simulated, then dropped or masked out by
    ``valid``) with the episode axis sharded over ``mesh`` (None: one device)."""

    batch: int
    padded: int
    mesh: Mesh | None

    @classmethod
    def over_devices(cls, batch: int, devices=None) -> EpisodeLayout:
        mesh = episode_mesh(devices)
        ndev = 1 if mesh is None else mesh.devices.size
        return cls(batch, -(-batch // ndev) * ndev, mesh)

    @property
    def sharding(self) -> NamedSharding | None:
        return None if self.mesh is None else NamedSharding(self.mesh, PartitionSpec("episodes"))

    def valid(self) -> jax.Array:
        """True for the ``batch`` episodes that count, False for the padding."""
        return jnp.arange(self.padded) < self.batch

    def put(self, episodes):
        """``episodes`` (``padded`` of them) sharded over the mesh."""
        return episodes if self.mesh is None else jax.device_put(episodes, self.sharding)

    def sample(self, sample_fn: Callable, key: jax.Array, start: int = 0):
        """Episodes ``start … start + padded − 1`` drawn by ``sample_fn(key, indices)`` where
        they will run: the indices are sharded over the mesh, and so are the episodes (no
        copy from one device to the others, no resharding program to compile)."""
        idx = self.put(np.arange(start, start + self.padded, dtype=np.int32))
        return self.put(sample_fn(key, idx))


def simulate(
    robot: Robot,
    gains: Gains,
    spec: EpisodeSpec,
    key: jax.Array,
    n_episodes: int,
    config: ControllerConfig = ControllerConfig(),
    chunk_size: int = 256,
    decimate: int = 10,
    devices=None,
    progress: Callable[[int, int], None] | None = None,
    program_dir: Path | str | Literal["auto"] | None = "auto",
) -> SimResult:
    """Run ``n_episodes`` sampled episodes and return host-side metrics and envelopes.

    Args:
      robot, gains, spec: what to simulate. key: PRNG key of the episode sample.
      n_episodes: ≥ 1. config: controller options (the spec's sensing section overrides
        saturation and rate limit). chunk_size: episodes per compiled call (memory bound);
        rounded up to a multiple of the device count. decimate: envelope sample period [steps].
      devices: devices to shard over (default all: with several processes
        (:mod:`nsi_jax.runtime.distributed`), every process's; each process then samples the
        episodes
        of its own devices and gets every episode's results back). progress: callback(done,
        total).
      program_dir: folder of serialized programs (:mod:`nsi_jax.runtime.program_cache`); "auto" uses
        the one :func:`nsi_jax.runtime.cache.enable` turned on (none by default); None traces here.
    """
    if n_episodes < 1:
        raise ConfigError(f"episodes: must be >= 1, got {n_episodes}")
    if chunk_size < 1 or decimate < 1:
        raise ConfigError("chunk_size and decimate must be >= 1")
    push_body_ids(robot, spec)  # unknown body names fail here, before any compile
    layout = EpisodeLayout.over_devices(min(chunk_size, n_episodes), devices)
    mesh, sharding, chunk = layout.mesh, layout.sharding, layout.padded
    if program_dir == "auto":
        program_dir = cache.program_dir()
    # several processes: each loads (or traces) and compiles the programs at its own pace,
    # then they run together (nsi_jax.runtime.distributed.run_together)
    multi = jax.process_count() > 1
    program_dir = None if program_dir is None else Path(program_dir)
    fn = batch_program(robot, spec, config, decimate, program_dir)
    sample_chunk = sample_program(robot, spec, program_dir)
    # replicated: gains from a file and the tuner's replicated θ run the same program
    gains = replicate(gains, mesh)
    outs, eps_all = [], []
    n_chunks = -(-n_episodes // chunk)
    for start in range(0, n_episodes, chunk):
        count = min(chunk, n_episodes - start)
        # padded chunk: the extra episodes are dropped below
        if multi:  # global arrays: each process samples the episodes of its own devices
            distributed.doing(f"simulate chunk {start // chunk + 1}/{n_chunks}")
            eps = distributed.shard_from_local(
                lambda a, b, s=start: sample_chunk(key, jnp.arange(s + a, s + b)), chunk, sharding
            )
            out = distributed.run_together(fn, gains, eps)
            out, eps_host = distributed.gather((out, eps), mesh)
            outs.append(jax.tree.map(lambda x, c=count: x[:c], out))
            eps_all.append(jax.tree.map(lambda x, c=count: x[:c], eps_host))
            if progress is not None:
                progress(start + count, n_episodes)
            continue
        eps = layout.sample(sample_chunk, key, start)
        out = fn(gains, eps)
        out = jax.tree.map(lambda x, c=count: np.asarray(x)[:c], out)
        outs.append(out)
        eps_all.append(
            jax.tree.map(
                lambda x, c=count: (
                    np.asarray(jax.random.key_data(x))[:c]
                    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
                    else np.asarray(x)[:c]
                ),
                eps,
            )
        )
        if progress is not None:
            progress(start + count, n_episodes)
    cat = lambda *xs: np.concatenate(xs, axis=0)  # noqa: E731
    out = jax.tree.map(cat, *outs)
    body_names = spec.pushes.bodies or default_push_bodies(robot)
    return SimResult(
        metrics=out.metrics,
        envelope=out.envelope,
        envelope_dt_s=decimate * spec.timing.control_dt_s,
        episodes=jax.tree.map(cat, *eps_all),
        push_body_names=tuple(body_names),
        spec=spec,
    )
