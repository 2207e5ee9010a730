"""The recorded torques replayed in MJX on short windows restarted from the log.

Multiple shooting: window w starts near the logged state of sample s_w and integrates the
engine's plant (:func:`nsi_jax.simulation.scenario.plant_model`, its friction and its physics
step) for W steps under the logged torque of each step (shifted by the delay, plus the robot's
nominal gravity when the robot adds it, plus the offset). A wrong guess cannot diverge over a
long horizon: every window starts again from the log.

Each window's start state is an unknown of its own, ``u`` (2n,): the offset from the logged
sample in units of the residual scales. It cannot be the logged sample itself: the sample's
velocity noise also entered the commanded torque (the controller damped what it measured), so
a replay that starts from the noisy sample and applies that torque at once cancels part of the
noise, and a too-short delay fits better than the true one. With the start fitted to the whole
window (:mod:`~nsi_jax.identify.fit` eliminates it window by window), the noise of one sample
weighs no more than any other.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nsi_jax.plant import physics
from nsi_jax.plant._mjx import mjx
from nsi_jax.plant.dynamics import gravity_torque
from nsi_jax.plant.robot import Robot
from nsi_jax.runtime.jit import program_builder, program_jit
from nsi_jax.simulation.episodes import EpisodeSpec, RandomizationSpec, TimingSpec
from nsi_jax.simulation.scenario import coulomb_friction, plant_model

from .log import RobotLog
from .unknowns import split


class PlantParams(NamedTuple):
    """The fields of an episode that :func:`~nsi_jax.simulation.scenario.plant_model` reads."""

    payload_mass: jax.Array
    payload_com: jax.Array
    damping_scale: jax.Array


class Windows(NamedTuple):
    """A batch of B windows of W steps (numpy or jax arrays).

    q0, qdot0: (B, n) logged start state; tau: (B, W, n) torque applied at each step before
    offset and friction [Nm]; q, qdot: (B, W, n) logged state after each step; weight: (B,)
    1 for a window that counts, 0 for padding or a rejected window.
    """

    q0: np.ndarray
    qdot0: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    weight: np.ndarray


@dataclasses.dataclass(frozen=True)
class Scales:
    """Residual scales: a velocity error of ``qdot_rad_s`` or a position error of ``q_rad``
    costs 1 (the default spec's sensor noise)."""

    qdot_rad_s: float = 5e-3
    q_rad: float = 1e-4


def _spec(dt_s: float) -> EpisodeSpec:
    # ranges off their neutral values switch the engine's payload and damping fields on
    return EpisodeSpec(
        timing=TimingSpec(duration_s=max(1.0, dt_s), control_dt_s=dt_s),
        randomization=RandomizationSpec(payload_mass_kg=(0.0, 1.0), joint_damping_scale=(0.0, 2.0)),
    )


def rollout(robot: Robot, dt_s: float, x: jax.Array, q0, qdot0, tau) -> tuple[jax.Array, jax.Array]:
    """(q, q̇) (W, n) after each of W steps from (q0, q̇0) under torques ``tau`` (W, n) with
    parameters ``x`` (the :class:`~nsi_jax.identify.unknowns.Layout` vector)."""
    n = robot.n
    mass, com, friction, damping, offset = split(x, n)
    m = plant_model(robot, _spec(dt_s), PlantParams(mass, com, damping))

    def step(state, tau_k):
        q, qd = state
        d = physics.prepare(m, robot.data_template.replace(qpos=q, qvel=qd))
        applied = tau_k + offset - coulomb_friction(friction, qd)
        d = physics.finish(m, d, applied)
        return (d.qpos, d.qvel), (d.qpos, d.qvel)

    _, (q, qd) = jax.lax.scan(step, (q0, qdot0), tau)
    return q, qd


def start_state(scales: Scales, q0, qdot0, u) -> tuple[jax.Array, jax.Array]:
    """A window's start (q, q̇): the logged sample plus ``u`` (2n,) residual scales."""
    n = q0.shape[-1]
    return q0 + scales.q_rad * u[..., :n], qdot0 + scales.qdot_rad_s * u[..., n:]


def residuals_one(robot: Robot, dt_s: float, scales: Scales, x, u, q0, qdot0, tau, q, qdot):
    """(W·2n,) scaled residuals predicted − logged (velocities, then positions) of one window
    started at :func:`start_state` ``(q0, qdot0, u)``."""
    qs, qds = start_state(scales, q0, qdot0, u)
    qp, qdp = rollout(robot, dt_s, x, qs, qds, tau)
    return jnp.concatenate(
        [((qdp - qdot) / scales.qdot_rad_s).ravel(), ((qp - q) / scales.q_rad).ravel()]
    )


def window_residuals(robot: Robot, dt_s: float, scales: Scales, x, u, w: Windows) -> jax.Array:
    """(B, W·2n) scaled residuals of the windows ``w`` with start offsets ``u`` (B, 2n),
    weighted (a window of weight 0 has zero residuals)."""

    def one(u_b, q0, qd0, tau, q, qd):
        return residuals_one(robot, dt_s, scales, x, u_b, q0, qd0, tau, q, qd)

    r = jax.vmap(one)(u, w.q0, w.qdot0, w.tau, w.q, w.qdot)
    return r * jnp.sqrt(w.weight)[:, None]


@program_builder(maxsize=8)
def nominal_gravity_program(robot: Robot):
    """``jit(q (T, n) -> g(q) (T, n))``: the nominal gravity torque at each logged posture."""
    nominal = robot.mjx_model

    def one(q):
        d = robot.data_template.replace(qpos=q, qvel=jnp.zeros_like(q))
        return gravity_torque(robot, nominal, mjx.kinematics(nominal, d))

    return program_jit(jax.vmap(one))


def applied_torque(robot: Robot, log: RobotLog, delay: int) -> np.ndarray:
    """(T, n) torque reaching the joints at each sample under ``delay`` steps: the logged
    command of ``delay`` samples before (the first sample's before the log starts), plus the
    nominal gravity at the logged posture when the robot adds it."""
    tau = np.concatenate([np.repeat(log.tau_Nm[:1], delay, axis=0), log.tau_Nm[: len(log) - delay]])
    if log.gravity == "added-by-robot":
        q = jnp.asarray(log.q_rad, robot.dtype)
        tau = tau + np.asarray(nominal_gravity_program(robot)(q), np.float64)
    return tau


def window_starts(log_len: int, length: int, first: int, max_windows: int) -> np.ndarray:
    """Start samples of contiguous windows of ``length`` steps from ``first``, evenly spread
    over the log when more than ``max_windows`` would fit."""
    count = (log_len - 1 - first) // length
    starts = first + length * np.arange(count)
    if count > max_windows:
        starts = starts[np.round(np.linspace(0, count - 1, max_windows)).astype(int)]
    return starts


def make_windows(
    log: RobotLog, tau_applied: np.ndarray, starts: np.ndarray, length: int
) -> Windows:
    """The windows starting at ``starts`` (samples), each ``length`` steps long, from the
    logged sample at each start (the start offsets are fitted, see the module docstring)."""
    idx = starts[:, None] + 1 + np.arange(length)[None, :]  # samples after each step
    return Windows(
        q0=log.q_rad[starts],
        qdot0=log.qdot_rad_s[starts],
        tau=tau_applied[idx - 1],
        q=log.q_rad[idx],
        qdot=log.qdot_rad_s[idx],
        weight=np.ones(len(starts)),
    )
