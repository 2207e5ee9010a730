"""A synthetic robot log recorded by the episode engine from hidden plant parameters.

:func:`make_log` runs ONE episode of the engine (:func:`nsi_jax.simulation.loop.episode_fn` with
``trace=True``: the same closed loop, pushes, delay line and sensor noise as ``simulate``) with the
plant's payload, friction, damping and delay set to the hidden values, and records what a robot
logs: the measured (noisy) joint positions and velocities and the commanded torque (without the
nominal gravity when the robot adds it, less the hidden torque offset, so that applied = logged +
offset).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from nsi_jax.law.controller import ControllerConfig
from nsi_jax.law.gains import Gains
from nsi_jax.plant.robot import Robot
from nsi_jax.simulation.episodes import EpisodeSpec, RandomizationSpec, TimingSpec, sample_one
from nsi_jax.simulation.loop import episode_fn

from .log import RobotLog


@dataclasses.dataclass(frozen=True)
class Truth:
    """Hidden plant parameters (per joint: tuples of n). The identification's names."""

    payload_mass_kg: float
    payload_com_m: tuple[float, float, float]
    friction_Nm: tuple[float, ...]
    damping_scale: tuple[float, ...]
    offset_Nm: tuple[float, ...]
    delay_steps: int

    def vector(self) -> np.ndarray:
        """The :class:`~nsi_jax.identify.unknowns.Layout` vector of these values."""
        return np.array(
            [
                self.payload_mass_kg,
                *self.payload_com_m,
                *self.friction_Nm,
                *self.damping_scale,
                *self.offset_Nm,
            ]
        )

    @staticmethod
    def draw(seed: int, n: int) -> Truth:
        """Plausible hidden values: payload 0.3-1.5 kg with its COM up to 5 cm from the
        flange, friction 0.1-0.8 Nm, damping 0.5-2 x the model's, offsets up to 0.3 Nm,
        delay 0-2 steps."""
        rng = np.random.default_rng(seed)
        com = rng.normal(size=3)
        com = com / np.linalg.norm(com) * rng.uniform(0.01, 0.05)
        return Truth(
            payload_mass_kg=float(rng.uniform(0.3, 1.5)),
            payload_com_m=tuple(float(c) for c in com),
            friction_Nm=tuple(float(v) for v in rng.uniform(0.1, 0.8, n)),
            damping_scale=tuple(float(v) for v in rng.uniform(0.5, 2.0, n)),
            offset_Nm=tuple(float(v) for v in rng.uniform(-0.3, 0.3, n)),
            delay_steps=int(rng.integers(0, 3)),
        )


def log_spec(base: EpisodeSpec, duration_s: float, truth: Truth) -> EpisodeSpec:
    """``base`` lasting ``duration_s`` with one push per second of it (as ``base`` has one per
    episode), its payload, damping and friction switched on (their values are the truth's)."""
    pushes = dataclasses.replace(
        base.pushes, count=max(1, round(duration_s)), onset_s=(0.2, max(0.2, duration_s - 0.5))
    )
    hi = max(truth.delay_steps, base.sensing.delay_steps[1])
    return base.replace(
        timing=TimingSpec(duration_s=duration_s, control_dt_s=base.timing.control_dt_s),
        pushes=pushes,
        randomization=RandomizationSpec(
            payload_mass_kg=(0.0, 1.0), joint_damping_scale=(0.5, 1.5), joint_friction_Nm=(0.0, 1.0)
        ),
        sensing=dataclasses.replace(base.sensing, delay_steps=(0, hi)),
        diverge_error_m=10.0,  # a log is recorded to its end
    )


def make_log(
    robot: Robot,
    truth: Truth,
    base: EpisodeSpec,
    duration_s: float = 20.0,
    seed: int = 0,
    gains: Gains | None = None,
    gravity: str = "added-by-robot",
    config: ControllerConfig = ControllerConfig(),
) -> RobotLog:
    """A ``duration_s`` log at ``base``'s control rate of ``robot`` holding its start pose
    under ``gains`` (default gains), pushed once a second as in ``base``, with ``base``'s
    sensor noise and the hidden ``truth``. ``seed`` draws the pushes and the noise."""
    spec = log_spec(base, duration_s, truth)
    ep = sample_one(jax.random.PRNGKey(seed), spec, robot)
    dtype = robot.dtype
    ep = ep._replace(
        q_init=jnp.asarray(robot.q0, dtype),
        payload_mass=jnp.asarray(truth.payload_mass_kg, dtype),
        payload_com=jnp.asarray(truth.payload_com_m, dtype),
        damping_scale=jnp.asarray(truth.damping_scale, dtype),
        friction_Nm=jnp.asarray(truth.friction_Nm, dtype),
        delay=jnp.asarray(truth.delay_steps, jnp.int32),
    )
    run = jax.jit(episode_fn(robot, spec, config, decimate=10, trace=True))
    _, tr = run(Gains.default(robot) if gains is None else gains, ep)
    tr = jax.tree.map(lambda a: np.asarray(a, np.float64), tr)
    tau = tr.tau_cmd - np.asarray(truth.offset_Nm)
    if gravity == "added-by-robot":
        tau = tau - tr.g_nominal
    T = tau.shape[0]
    return RobotLog(
        t_s=np.arange(T) * spec.timing.control_dt_s,
        q_rad=tr.q_meas,
        qdot_rad_s=tr.qdot_meas,
        tau_Nm=tau,
        gravity=gravity,
    )
