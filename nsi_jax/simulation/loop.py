"""One episode's closed loop as named steps: sense, act, account, freeze; the time scans.

:func:`episode_fn` gives the pure function simulating ONE episode (the engine vmaps it).
Everything static (robot, spec, controller options, decimation) is an :class:`EpisodeStatics`;
what one episode's draw fixes before the first step (its plant, held pose, push windows) an
:class:`EpisodeSetup`; what one step hands the next a :class:`Carry`. Each control step is

1. :func:`sense`: the plant's terms at the current state, as the controller's sensors give
   them (nominal gravity: the payload is unknown to the controller);
2. :func:`act`: the law's torque, through the delay line and friction, plus the episode's
   body wrenches, integrated by the physics;
3. :func:`account`: the errors at the state the controller acted on, divergence, the metric
   accumulators;
4. :func:`freeze`: a diverged (or finished) episode keeps its state.

A window of ``decimate`` steps is one inner scan (:func:`window`) whose maximum error is one
sample of the envelope; :func:`run_episode` scans the windows and finalizes the metrics. A
traced episode (``trace=True``, static) also returns each step's :class:`StepTrace`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from ..errors import ConfigError
from ..law import linalg as la
from ..law import nullspace, rotations, sqrtm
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
from ..plant.dynamics import Terms, coriolis_times, gravity_torque, terms
from ..plant.robot import Robot
from ..plant.target import Target
from ..runtime.tree_data import register_tree_class
from . import metrics, scenario
from .episodes import Episodes, EpisodeSpec

Remat = Literal["none", "step", "window"]
REMAT_MODES: tuple[str, ...] = ("none", "step", "window")


@register_tree_class  # the output of the stored episode programs
class EpisodeOutput(NamedTuple):
    """Per-episode result: metrics and the decimated envelope.

    envelope: (T_dec, 2) max |e_p| [m] and max |e_R| [rad] over each decimation window.
    """

    metrics: metrics.EpisodeMetrics
    envelope: jax.Array


class StepTrace(NamedTuple):
    """One control step of a traced episode (:func:`episode_fn` with ``trace=True``).

    q_meas, qdot_meas: (n,) what the controller read (noisy) [rad, rad/s]; tau_cmd: (n,) the
    law's torque at this step, before the delay line [Nm] (nominal gravity included when the
    controller compensates it); g_nominal: (n,) the nominal gravity torque at the true state
    [Nm]; q, qdot: (n,) the true state [rad, rad/s].
    """

    q_meas: jax.Array
    qdot_meas: jax.Array
    tau_cmd: jax.Array
    g_nominal: jax.Array
    q: jax.Array
    qdot: jax.Array


@dataclasses.dataclass(frozen=True)
class EpisodeStatics:
    """What every episode of a program shares (static under jit): the robot, the spec, the
    controller options with the spec's sensing section applied (saturation, rate limit,
    control period), the envelope's decimation [steps] and the robot's torque limits [Nm]."""

    robot: Robot
    spec: EpisodeSpec
    cfg: ControllerConfig
    decimate: int
    limits: jax.Array

    @property
    def steps(self) -> int:
        return self.spec.timing.steps

    @property
    def dt_s(self) -> float:
        return self.spec.timing.control_dt_s

    @property
    def windows(self) -> int:
        """Envelope samples: ceil(steps / decimate) (the last window runs past the end)."""
        return -(-self.steps // self.decimate)


def episode_statics(
    robot: Robot, spec: EpisodeSpec, config: ControllerConfig, decimate: int
) -> EpisodeStatics:
    """``config`` with the spec's sensing section (it overrides saturation and rate limit)."""
    cfg = dataclasses.replace(
        config,
        saturate=spec.sensing.saturate,
        torque_rate_limit_Nm_per_s=spec.sensing.torque_rate_limit_Nm_per_s,
        control_dt_s=spec.timing.control_dt_s,
    )
    return EpisodeStatics(robot, spec, cfg, decimate, jnp.asarray(robot.torque_limits, robot.dtype))


class EpisodeSetup(NamedTuple):
    """What one episode's draw fixes before its first step.

    m: the plant (:func:`nsi_jax.simulation.scenario.plant_model`); pose0: the held start
    pose; onset: (k,) push onsets [steps]; window_end: (k,) where each push's settling window
    ends (the next onset, or the episode's end) [steps]; push_end: (k,) onset + duration.
    """

    m: mjx.Model
    pose0: Target
    onset: jax.Array
    window_end: jax.Array
    push_end: jax.Array


class Carry(NamedTuple):
    """What one control step hands the next: the physics state (the fields of
    :data:`STATE_FIELDS`), the controller state, the torque delay line (max delay + 1, n), the
    last counted torque, the metric accumulators (one set per push), the diverged flag and
    the step that diverged (−1: none)."""

    state: dict
    cs: ControllerState
    buf: jax.Array
    tau_prev: jax.Array
    acc: metrics.Accumulator
    bad: jax.Array
    bad_step: jax.Array


STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time")


def physics_state(d: mjx.Data) -> dict[str, jax.Array]:
    """The fields of MJX data that one step carries to the next (the rest is recomputed)."""
    return {f: getattr(d, f) for f in STATE_FIELDS}


def initial_carry(robot: Robot, spec: EpisodeSpec, state, g0: jax.Array) -> Carry:
    """The time scans' first carry: the delay line and the last torque hold the initial
    gravity torque ``g0``; accumulators zero, not diverged."""
    return Carry(
        state,
        ControllerState.zeros(robot),
        jnp.tile(g0, (scenario.delay_slots(spec), 1)),
        g0,
        metrics.init(robot.n, spec.pushes.count, robot.dtype),
        jnp.zeros((), bool),
        jnp.full((), -1, jnp.int32),
    )


def carry_bytes(robot: Robot, spec: EpisodeSpec) -> int:
    """Bytes that reverse mode with ``remat="step"`` keeps per step and episode: the scan's
    carry and the damping update's two square roots (6 × 6 and n × n, saved by
    :data:`STEP_POLICY`; counted whatever the damping modes)."""
    g0 = jnp.zeros(robot.n, robot.dtype)
    carry = jax.eval_shape(
        lambda: initial_carry(robot, spec, physics_state(robot.data_template), g0)
    )
    roots = (6 * 6 + robot.n * robot.n) * jnp.dtype(robot.dtype).itemsize
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carry))) + roots


def null_error(J: jax.Array, dq: jax.Array) -> jax.Array:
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


def per_episode(tree, anchor: jax.Array, gains=None):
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


def episode_setup(
    st: EpisodeStatics, ep: Episodes
) -> tuple[EpisodeSetup, dict[str, jax.Array], jax.Array]:
    """(setup, initial physics state, initial gravity torque g0 [Nm]) of episode ``ep``.

    Every control step starts with ``physics.prepare``, so the initial data needs only the
    state; one kinematics pass gives the held pose and the initial gravity torque.
    """
    robot, nominal, T = st.robot, st.robot.mjx_model, st.steps
    m = scenario.plant_model(robot, st.spec, ep)
    d0 = robot.data_template.replace(qpos=ep.q_init, qvel=jnp.zeros_like(ep.q_init))
    kin = mjx.kinematics(nominal, d0)
    pose0 = Target.hold_from_kinematics(robot, kin, ep.q_init)
    g0 = gravity_torque(robot, nominal, kin, body_ipos=nominal.body_ipos)
    onset = ep.push_onset
    later = jnp.where(onset[None, :] > onset[:, None], onset[None, :], T)
    window_end = jnp.min(later, axis=1) if st.spec.pushes.count else jnp.zeros(0, jnp.int32)
    setup = EpisodeSetup(m, pose0, onset, window_end, onset + ep.push_steps)
    return setup, physics_state(d0), g0


def sense(
    st: EpisodeStatics, m: mjx.Model, d: mjx.Data, ep: Episodes, step: jax.Array
) -> tuple[Terms, Terms]:
    """(true terms, measured terms) at the state in ``d`` (after ``physics.prepare``).

    The controller compensates the nominal gravity (the payload is unknown to it); static:
    without a payload (mass range [0, 0], sampled as exactly 0) the plant's body COMs in ``d``
    are the nominal ones, so d.xipos serves. With Coriolis compensation and a payload the
    controller's C(q, q̇) q̇ (robot-side families) is the plant's bias force minus the plant's
    gravity; Terms.c = qfrc_bias − g_nominal would also hand it the payload's (unknown) gravity.
    """
    robot, cfg, nominal = st.robot, st.cfg, st.robot.mjx_model
    payload_on = st.spec.randomization.payload_on
    ipos = nominal.body_ipos if payload_on else None
    g_nominal = gravity_torque(robot, nominal, d, body_ipos=ipos)
    t = terms(robot, d, model=m, with_jdot=cfg.feedforward, g=g_nominal)
    if cfg.coriolis_compensation and payload_on:
        t = t._replace(c=d.qfrc_bias - gravity_torque(robot, m, d))
    return t, scenario.measured_terms(t, ep, st.spec, step)


class Action(NamedTuple):
    """One step's command: the law's new state, its torque entering the delay line [Nm], the
    torque leaving it [Nm], the updated delay line, and the physics data after the step."""

    cs: ControllerState
    tau_law: jax.Array
    tau_applied: jax.Array
    buf: jax.Array
    d_new: mjx.Data


def act(
    st: EpisodeStatics,
    gains: Gains,
    ep: Episodes,
    m: mjx.Model,
    d: mjx.Data,
    sensed: tuple[Terms, Terms, Target],
    carry: Carry,
    step: jax.Array,
) -> Action:
    """The law at the measured terms, the torque through the delay line and the joint
    friction, the episode's body wrenches, ``substeps`` physics steps."""
    t, tm, target = sensed
    cfg = st.cfg
    C_times = None
    if cfg.feedforward:
        v = joint_velocity_for_feedforward(tm, target, cfg)
        C_times = coriolis_times(st.robot, d, v, model=m)
    tau, cs_new = law(tm, gains, target, cfg, st.limits, carry.cs, C_times, st.dt_s, step)
    buf, tau_applied = scenario.delayed(carry.buf, tau, ep, step)
    tau_plant = scenario.plant_torque(st.spec, ep, tau_applied, t.qdot)
    xfrc = scenario.external_xfrc(st.robot, st.spec, d, ep, step)
    d_new = physics.advance(m, d, tau_plant, xfrc, st.spec.timing.substeps)
    return Action(cs_new, tau, tau_applied, buf, d_new)


class Accounted(NamedTuple):
    """One step's bookkeeping: whether it went bad, whether it counts, the counted torque
    [Nm] (the last one where it does not count), the accumulators, |e_p| [m] and |e_R| [rad]."""

    now_bad: jax.Array
    counted: jax.Array
    tau_m: jax.Array
    acc: metrics.Accumulator
    norms: tuple[jax.Array, jax.Array]


def account(
    st: EpisodeStatics,
    setup: EpisodeSetup,
    ep: Episodes,
    sensed: tuple[Terms, Terms, Target],
    a: Action,
    carry: Carry,
    valid: jax.Array,
    step: jax.Array,
) -> Accounted:
    """The errors at the state the controller acted on and the metrics of a ``valid`` step.

    Divergence: a non-finite state or torque, or an error beyond the spec's threshold, freezes
    the episode; the step that went bad is not counted in the metrics.
    """
    t, tm, target = sensed
    cfg, limits, dt = st.cfg, st.limits, st.dt_s
    e_p = t.p_world_ee - target.p_world_ee
    e_r = rotations.rotation_error_axis_angle(t.R_world_ee, target.R_world_ee)
    e_n = null_error(t.J, t.q - ep.q_init)
    finite = la.vall(jnp.isfinite(jnp.concatenate([a.d_new.qpos, a.d_new.qvel, a.tau_applied])))
    # |e_p|, |e_R| in the form metrics.update uses (one computation after CSE)
    ep_norm, er_norm = (jnp.sqrt(la.dot(x, x) + 1e-30) for x in (e_p, e_r))
    now_bad = valid & (~finite | (ep_norm > st.spec.diverge_error_m))
    counted = valid & ~now_bad
    tau_m = jnp.where(counted, a.tau_applied, carry.tau_prev)
    sat = ~la.vall(~(jnp.abs(tau_m) >= limits * (1 - 1e-6)))
    acc = metrics.update(
        carry.acc,
        step,
        counted,
        e_p,
        e_r,
        e_n,
        tau_m,
        (tau_m - carry.tau_prev) / dt,
        sat,
        st.spec.settle_band_m,
        setup.onset,
        setup.window_end,
        tau_commanded=tm.g + a.cs.tau_cmd if cfg.gravity_compensation else a.cs.tau_cmd,
        torque_limits=limits,
        dtau_requested=a.cs.dtau_requested,
        rate_limit_step_Nm=rate_limit_step(cfg, dt),  # the robot's limiter, weighed here
    )
    return Accounted(now_bad, counted, tau_m, acc, (ep_norm, er_norm))


def freeze(st: EpisodeStatics, carry: Carry, a: Action, b: Accounted, step: jax.Array) -> Carry:
    """The next carry: only the state is carried (every other field of the data is
    recomputed from it by prepare()); a frozen (diverged or finished) episode keeps its
    state."""
    bad_step = jnp.where(b.now_bad & (carry.bad_step < 0), step, carry.bad_step)
    keep = carry.bad | b.now_bad | (step >= st.steps)
    new_state = physics_state(a.d_new)
    state = jax.tree.map(lambda old, new: jnp.where(keep, old, new), carry.state, new_state)
    cs = jax.tree.map(lambda old, new: jnp.where(keep, old, new), carry.cs, a.cs)
    return Carry(state, cs, a.buf, b.tau_m, b.acc, carry.bad | b.now_bad, bad_step)


def control_step(
    st: EpisodeStatics,
    gains: Gains,
    ep: Episodes,
    setup: EpisodeSetup,
    carry: Carry,
    step: jax.Array,
    trace: bool = False,
) -> tuple[Carry, jax.Array | tuple[jax.Array, StepTrace]]:
    """One control step of one episode: (next carry, (2,) envelope sample |e_p| [m], |e_R|
    [rad], zero where the step is not counted); with ``trace`` (static) the sample and the
    step's :class:`StepTrace`."""
    valid = (step < st.steps) & ~carry.bad
    d = physics.prepare(setup.m, st.robot.data_template.replace(**carry.state))
    t, tm = sense(st, setup.m, d, ep, step)
    sensed = (t, tm, scenario.target_at(st.spec, setup.pose0, ep, step))
    a = act(st, gains, ep, setup.m, d, sensed, carry, step)
    b = account(st, setup, ep, sensed, a, carry, valid, step)
    carry = freeze(st, carry, a, b, step)
    env = jnp.where(b.counted, jnp.stack(b.norms), 0.0)
    if trace:
        return carry, (env, StepTrace(tm.q, tm.qdot, a.tau_law, t.g, t.q, t.qdot))
    return carry, env


def window(
    st: EpisodeStatics, step_fn: Callable, carry: Carry, j: jax.Array, trace: bool = False
) -> tuple[Carry, jax.Array | tuple[jax.Array, StepTrace]]:
    """Window ``j``: ``decimate`` control steps; (carry, their maximum envelope sample), with
    ``trace`` (static) (carry, (that sample, the steps' StepTrace (decimate, ...)))."""
    steps = j * st.decimate + jnp.arange(st.decimate, dtype=jnp.int32)
    carry, env = jax.lax.scan(step_fn, carry, steps)
    if trace:
        env, recorded = env
        return carry, (jnp.max(env, axis=0), recorded)
    return carry, jnp.max(env, axis=0)


# What the backward pass keeps of a checkpointed step besides its carry: the damping update's
# matrix square roots (their iteration is most of the update's cost; recomputing the step for
# its residuals then skips it). Per step and episode (6² + n²) floats more, saved also at
# held steps (the update's lax.cond returns them at every step).
STEP_POLICY = jax.checkpoint_policies.save_only_these_names(sqrtm.CHECKPOINT_NAME)


def run_episode(
    st: EpisodeStatics, remat: Remat, gains: Gains, ep: Episodes, trace: bool = False
) -> EpisodeOutput | tuple[EpisodeOutput, StepTrace]:
    """Episode ``ep`` under ``gains``: the windows' scan, then the metrics; with ``trace``
    (static) also the per-step :class:`StepTrace` (T, ...).

    "step": the backward pass recomputes each step from its carry; "window": it recomputes a
    window keeping one carry per step, and each step from that. Both sit in a scan body,
    which already keeps XLA from merging a recomputation with the forward pass: no CSE
    barriers needed (prevent_cse=False, as jax.checkpoint's documentation advises under scan).
    """
    setup, state0, g0 = episode_setup(st, ep)
    remat_fn = functools.partial(jax.checkpoint, prevent_cse=False)
    step_fn = functools.partial(control_step, st, gains, ep, setup, trace=trace)
    if remat != "none":
        step_fn = remat_fn(step_fn, policy=STEP_POLICY)
    window_fn = functools.partial(window, st, step_fn, trace=trace)
    if remat == "window":
        window_fn = remat_fn(window_fn)
    carry0 = per_episode(initial_carry(st.robot, st.spec, state0, g0), ep.q_init, gains)
    carry, env = jax.lax.scan(window_fn, carry0, jnp.arange(st.windows, dtype=jnp.int32))
    if trace:  # (windows, decimate, ...) -> (T, ...): the last window runs past the end
        env, recorded = env
        recorded = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[: st.steps], recorded)
    out = metrics.finalize(
        carry.acc,
        st.dt_s,
        setup.push_end,
        setup.window_end,
        carry.bad,
        carry.bad_step,
        total_steps=st.steps,
    )
    if trace:
        return EpisodeOutput(metrics=out, envelope=env), recorded
    return EpisodeOutput(metrics=out, envelope=env)


def episode_fn(
    robot: Robot,
    spec: EpisodeSpec,
    config: ControllerConfig,
    decimate: int,
    remat: Remat = "none",
    trace: bool = False,
) -> Callable[[Gains, Episodes], EpisodeOutput]:
    """The pure function simulating ONE episode (vmap it). Static: robot, spec, config.

    ``trace``: also return the per-step :class:`StepTrace` (T, ...) as ``(output, trace)``,
    for short runs that record a robot log (memory grows with the steps).

    ``remat``, for reverse-mode gradients (see :data:`REMAT_MODES`):

    - "none": no ``jax.checkpoint`` (forward programs; reverse mode would keep every step's
      residuals: gigabytes);
    - "step": a checkpoint around each control step. The backward pass keeps one carry per
      step (:func:`carry_bytes` per episode and step: the physics state, controller state and
      accumulators, and the damping update's square roots, :data:`STEP_POLICY`) and
      evaluates each step twice in all (the roots' iteration once). The cheapest gradient
      where its memory fits;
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
    statics = episode_statics(robot, spec, config, decimate)
    return functools.partial(run_episode, statics, remat, trace=trace)
