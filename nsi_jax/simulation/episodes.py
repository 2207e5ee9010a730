"""Disturbance episodes: an :class:`EpisodeSpec` (what to randomize) and ``sample`` (a pytree).

``sample(key, spec, robot, n)`` draws episode i from ``jax.random.fold_in(key, i)``, so the
same key gives the same episodes whatever the batch split, chunk size or device count.
Times in the spec are seconds; in :class:`Episodes` they are control-step counts.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ..errors import ConfigError
from ..plant.robot import Robot
from ..runtime.config import from_dict, load_yaml, to_dict
from ..runtime.jit import program_builder, program_jit
from ..runtime.tree_data import register_tree_class

TARGET_KINDS = ("hold", "min_jerk", "circle")
PULSE_SHAPES = ("rect", "half_sine")
MAX_STEPS = 2**31 - 1  # step indices are int32 in the engine's scan


def _number(field: str, v: float, lo: float = 0.0, strict: bool = True) -> None:
    """``v`` finite and > ``lo`` (``strict``) or >= ``lo``; ConfigError naming ``field``."""
    if not (np.isfinite(v) and (v > lo if strict else v >= lo)):
        raise ConfigError(
            f"{field}: must be a finite number {'>' if strict else '>='} {lo}, got {v}"
        )


def _range(field: str, r: tuple[float, float], lo: float = 0.0, strict: bool = False) -> None:
    a, b = r
    if not (np.isfinite(a) and np.isfinite(b)) or a > b:
        raise ConfigError(f"{field}: expected [low, high] with low <= high, got {list(r)}")
    if a < lo or (strict and a <= lo):
        raise ConfigError(f"{field}: values must be {'>' if strict else '>='} {lo}, got {list(r)}")


@dataclasses.dataclass(frozen=True)
class TimingSpec:
    """duration_s [s] > 0; control_dt_s [s] (1 ms = the robot's 1 kHz loop); substeps: physics
    steps per control step (physics dt = control_dt_s / substeps, torque held in between)."""

    duration_s: float = 2.0
    control_dt_s: float = 0.001
    substeps: int = 1

    def __post_init__(self):
        _number("timing.duration_s", self.duration_s)
        _number("timing.control_dt_s", self.control_dt_s)
        if self.control_dt_s > self.duration_s:
            raise ConfigError(
                f"timing.control_dt_s: {self.control_dt_s} s is longer than the episode "
                f"(timing.duration_s {self.duration_s} s); the robot's loop is 0.001"
            )
        if self.duration_s / self.control_dt_s > MAX_STEPS:
            raise ConfigError(
                f"timing.duration_s: {self.duration_s} s is more than {MAX_STEPS} control steps "
                f"of {self.control_dt_s} s; shorten it"
            )
        if self.substeps < 1:
            raise ConfigError(f"timing.substeps: must be >= 1, got {self.substeps}")

    @property
    def steps(self) -> int:
        return max(1, round(self.duration_s / self.control_dt_s))


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    """kind: "hold" (the start pose), "min_jerk" (point to point: a goal at a random direction
    and a distance in distance_m, reached in move_time_s), "circle" (radius_m at frequency_hz
    in the world xy plane through the start point). The null-space posture q_d0 is the start
    posture."""

    kind: str = "hold"
    distance_m: tuple[float, float] = (0.05, 0.15)
    move_time_s: float = 1.0
    radius_m: float = 0.05
    frequency_hz: float = 0.5

    def __post_init__(self):
        if self.kind not in TARGET_KINDS:
            raise ConfigError(f"target.kind: unknown {self.kind!r}; choose one of {TARGET_KINDS}")
        _range("target.distance_m", self.distance_m)
        for f in ("move_time_s", "frequency_hz"):
            _number(f"target.{f}", getattr(self, f))
        _number("target.radius_m", self.radius_m, strict=False)


@dataclasses.dataclass(frozen=True)
class PushSpec:
    """``count`` pushes per episode on bodies drawn uniformly from ``bodies`` (default: the
    links from the elbow outward, i.e. the bodies of the last ceil(n/2) joints, which include
    the end-effector body). Random direction, magnitude in force_N [N], onset in onset_s [s],
    duration in duration_s [s], pulse shape "half_sine" or "rect". Force at the body's COM."""

    count: int = 1
    bodies: tuple[str, ...] = ()
    force_N: tuple[float, float] = (10.0, 40.0)
    onset_s: tuple[float, float] = (0.2, 1.0)
    duration_s: tuple[float, float] = (0.05, 0.2)
    shape: str = "half_sine"

    def __post_init__(self):
        if self.count < 0:
            raise ConfigError(f"pushes.count: must be >= 0, got {self.count}")
        _range("pushes.force_N", self.force_N)
        _range("pushes.onset_s", self.onset_s)
        _range("pushes.duration_s", self.duration_s, strict=True)
        if self.shape not in PULSE_SHAPES:
            raise ConfigError(f"pushes.shape: unknown {self.shape!r}; choose one of {PULSE_SHAPES}")


@dataclasses.dataclass(frozen=True)
class WrenchSpec:
    """Sustained wrench at the end-effector site for the whole episode, world frame."""

    force_N: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for f in ("force_N", "torque_Nm"):
            if not np.all(np.isfinite(getattr(self, f))):
                raise ConfigError(f"wrench.{f}: must be finite, got {list(getattr(self, f))}")


@dataclasses.dataclass(frozen=True)
class RandomizationSpec:
    """Plant randomization the controller does not know about.

    payload_mass_kg: point mass at the flange, range [kg]; payload_com_m: its offset from the
    flange, uniform in a ball of this radius [m]. joint_damping_scale: factor on the model's
    joint damping, range. joint_friction_Nm: Coulomb friction per joint (smooth, tanh with
    0.01 rad/s), range [Nm]. initial_offset_rad: uniform offset of the start posture from q0
    per joint [rad]."""

    payload_mass_kg: tuple[float, float] = (0.0, 0.0)
    payload_com_m: float = 0.0
    joint_damping_scale: tuple[float, float] = (1.0, 1.0)
    joint_friction_Nm: tuple[float, float] = (0.0, 0.0)
    initial_offset_rad: float = 0.0

    def __post_init__(self):
        _range("randomization.payload_mass_kg", self.payload_mass_kg)
        _range("randomization.joint_damping_scale", self.joint_damping_scale)
        _range("randomization.joint_friction_Nm", self.joint_friction_Nm)
        for f in ("payload_com_m", "initial_offset_rad"):
            _number(f"randomization.{f}", getattr(self, f), strict=False)

    # static switches: a randomization whose range is its neutral value is not simulated
    @property
    def payload_on(self) -> bool:
        return any(v != 0 for v in self.payload_mass_kg)

    @property
    def damping_scaled(self) -> bool:
        return any(v != 1 for v in self.joint_damping_scale)

    @property
    def friction_on(self) -> bool:
        return any(v != 0 for v in self.joint_friction_Nm)


@dataclasses.dataclass(frozen=True)
class SensingSpec:
    """Sensing and actuation realism. delay_steps: control delay range [steps] (the torque
    computed at step k is applied at step k + delay). q_noise_rad, qdot_noise_rad_s: white
    Gaussian measurement noise std. saturate: clip τ to the torque limits.
    torque_rate_limit_Nm_per_s: None = off (franka_ros: 1000)."""

    delay_steps: tuple[int, int] = (0, 0)
    q_noise_rad: float = 0.0
    qdot_noise_rad_s: float = 0.0
    saturate: bool = True
    torque_rate_limit_Nm_per_s: float | None = None

    def __post_init__(self):
        a, b = self.delay_steps
        if a < 0 or b < a:
            raise ConfigError(f"sensing.delay_steps: expected 0 <= low <= high, got {[a, b]}")
        for f in ("q_noise_rad", "qdot_noise_rad_s"):
            _number(f"sensing.{f}", getattr(self, f), strict=False)
        r = self.torque_rate_limit_Nm_per_s
        if r is not None and not (np.isfinite(r) and r > 0):
            raise ConfigError(
                f"sensing.torque_rate_limit_Nm_per_s: must be a finite number > 0, or null for "
                f"no limit, got {r}"
            )


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Everything an episode batch randomizes; load with ``EpisodeSpec.from_yaml(path)``.

    diverge_error_m: an episode whose position error exceeds this [m] (or whose state is not
    finite) is flagged diverged and frozen. settle_band_m: a push has settled once |e_p| is
    back within this band [m] of its value at the push onset.
    """

    timing: TimingSpec = TimingSpec()
    target: TargetSpec = TargetSpec()
    pushes: PushSpec = PushSpec()
    wrench: WrenchSpec = WrenchSpec()
    randomization: RandomizationSpec = RandomizationSpec()
    sensing: SensingSpec = SensingSpec()
    diverge_error_m: float = 0.5
    settle_band_m: float = 0.002

    def __post_init__(self):
        for f in ("diverge_error_m", "settle_band_m"):
            _number(f, getattr(self, f))

    @staticmethod
    def from_yaml(path: str | Path) -> EpisodeSpec:
        return load_yaml(EpisodeSpec, path)

    @staticmethod
    def from_dict(data: dict) -> EpisodeSpec:
        return from_dict(EpisodeSpec, data)

    def to_dict(self) -> dict:
        return to_dict(self)

    def replace(self, **changes) -> EpisodeSpec:
        return dataclasses.replace(self, **changes)


def program_spec(spec: EpisodeSpec) -> EpisodeSpec:
    """``spec`` as the episode program sees it: the ranges that only the sampler reads (the
    randomization's, the pushes' magnitude, onset, duration and bodies, the delay's low end)
    replaced by fixed ones with the same static switches (payload, damping, friction on or
    off; the delay line's length). The episode, evaluation and gradient programs are built and
    cached for this spec, so specs that differ only in those ranges (a tuning scenario and the
    one ``identify`` centres on a robot's estimates) share their compiled programs; the
    sampler keeps the whole spec."""
    r, d = spec.randomization, PushSpec()
    return spec.replace(
        randomization=RandomizationSpec(
            payload_mass_kg=(0.0, 1.0) if r.payload_on else (0.0, 0.0),
            joint_damping_scale=(0.5, 1.5) if r.damping_scaled else (1.0, 1.0),
            joint_friction_Nm=(0.0, 1.0) if r.friction_on else (0.0, 0.0),
        ),
        pushes=dataclasses.replace(
            spec.pushes, bodies=(), force_N=d.force_N, onset_s=d.onset_s, duration_s=d.duration_s
        ),
        sensing=dataclasses.replace(spec.sensing, delay_steps=(0, spec.sensing.delay_steps[1])),
    )


@register_tree_class  # the output of the stored sampler program
class Episodes(NamedTuple):
    """Sampled episodes (pytree; leading batch axis when batched). k = pushes per episode.

    Attributes:
      q_init: (n,) start posture [rad]; also the null-space posture q_d0.
      goal_offset_world: (3,) min-jerk goal minus start position [m].
      push_body: (k,) body ids; push_force_world: (k, 3) peak force [N];
      push_onset: (k,) first step; push_steps: (k,) duration [steps].
      wrench_world: (6,) sustained wrench at the end-effector site [N, Nm].
      payload_mass: () [kg]; payload_com: (3,) offset in the flange body frame [m].
      damping_scale: (n,); friction_Nm: (n,); delay: () int [steps].
      noise_key: PRNG key for the measurement noise.
    """

    q_init: jax.Array
    goal_offset_world: jax.Array
    push_body: jax.Array
    push_force_world: jax.Array
    push_onset: jax.Array
    push_steps: jax.Array
    wrench_world: jax.Array
    payload_mass: jax.Array
    payload_com: jax.Array
    damping_scale: jax.Array
    friction_Nm: jax.Array
    delay: jax.Array
    noise_key: jax.Array


def default_push_bodies(robot: Robot) -> tuple[str, ...]:
    """Bodies of the last ceil(n/2) joints: the elbow outward, end-effector body included."""
    mj = robot.mj_model
    start = robot.n // 2
    ids = [int(b) for b in robot.dof_body[start:]]
    if robot.ee_body_id not in ids:
        ids.append(robot.ee_body_id)
    return tuple(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, b) for b in ids)


def push_body_ids(robot: Robot, spec: EpisodeSpec) -> np.ndarray:
    """Body ids of ``spec.pushes.bodies`` (default list if empty); ConfigError names unknown."""
    mj = robot.mj_model
    names = spec.pushes.bodies or default_push_bodies(robot)
    ids = []
    for name in names:
        b = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, name)
        if b <= 0:
            known = [mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, mj.nbody)]
            raise ConfigError(
                f"pushes.bodies: unknown body {name!r}; bodies of {robot.name}: {known}"
            )
        ids.append(b)
    return np.asarray(ids, np.int32)


def _unit(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    v = jax.random.normal(key, (*shape, 3))
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _uniform(key, r, shape=()):
    return jax.random.uniform(key, shape, minval=r[0], maxval=r[1])


def sample_one(key: jax.Array, spec: EpisodeSpec, robot: Robot) -> Episodes:
    """One episode from ``key`` (traceable)."""
    ks = jax.random.split(key, 12)
    n, dt = robot.n, spec.timing.control_dt_s
    p, r, s = spec.pushes, spec.randomization, spec.sensing
    k = p.count
    bodies = jnp.asarray(push_body_ids(robot, spec))
    lo, hi = robot.q_limits[:, 0], robot.q_limits[:, 1]
    q = jnp.asarray(robot.q0) + _uniform(ks[0], (-1.0, 1.0), (n,)) * r.initial_offset_rad
    q = jnp.clip(q, jnp.asarray(lo), jnp.asarray(hi))
    dist = _uniform(ks[1], spec.target.distance_m)
    ball = _unit(ks[2], ()) * r.payload_com_m * jax.random.uniform(ks[3]) ** (1 / 3)
    return Episodes(
        q_init=q.astype(robot.dtype),
        goal_offset_world=(_unit(ks[4], ()) * dist).astype(robot.dtype),
        push_body=bodies[jax.random.randint(ks[5], (k,), 0, len(bodies))],
        push_force_world=(_unit(ks[6], (k,)) * _uniform(ks[7], p.force_N, (k, 1))).astype(
            robot.dtype
        ),
        push_onset=jnp.round(_uniform(ks[8], p.onset_s, (k,)) / dt).astype(jnp.int32),
        push_steps=jnp.maximum(
            1, jnp.round(_uniform(ks[9], p.duration_s, (k,)) / dt).astype(jnp.int32)
        ),
        wrench_world=jnp.asarray(spec.wrench.force_N + spec.wrench.torque_Nm, robot.dtype),
        payload_mass=_uniform(ks[10], r.payload_mass_kg).astype(robot.dtype),
        payload_com=ball.astype(robot.dtype),
        damping_scale=_uniform(ks[11], r.joint_damping_scale, (n,)).astype(robot.dtype),
        friction_Nm=_uniform(jax.random.fold_in(ks[11], 1), r.joint_friction_Nm, (n,)).astype(
            robot.dtype
        ),
        delay=jax.random.randint(
            jax.random.fold_in(ks[11], 2), (), s.delay_steps[0], s.delay_steps[1] + 1
        ),
        noise_key=jax.random.fold_in(ks[11], 3),
    )


def sample(key: jax.Array, spec: EpisodeSpec, robot: Robot, n: int, start: int = 0) -> Episodes:
    """Episodes ``start .. start + n - 1`` (batch axis 0); episode i uses ``fold_in(key, i)``."""
    if n < 1:
        raise ConfigError(f"episodes: must be >= 1, got {n}")
    return sampler(spec, robot)(key, jnp.arange(start, start + n))


@program_builder(maxsize=16)
def sampler(spec: EpisodeSpec, robot: Robot):
    """``jit((key, indices (B,)) -> Episodes)``: episode i drawn from ``fold_in(key, i)``."""

    def f(key, idx):
        return jax.vmap(lambda i: sample_one(jax.random.fold_in(key, i), spec, robot))(idx)

    return program_jit(f)
