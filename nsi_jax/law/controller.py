"""The null-space Cartesian impedance law (Ott 2008; the README's "Concepts").

    τ = g + Jᵀ F_imp + P τ₀
    F_imp = −K_d x̃ − D_d (ẋ − ẋ_d) [+ Λ ẍ_d + μ ẋ_d]          (feedforward, optional)
    τ₀    = −K_n (q − q_d0) − D_n q̇
    P     = M Zᵀ (Z M Zᵀ)⁻¹ Z  (dynamic, default) | Zᵀ (Z Zᵀ)⁻¹ Z (kinematic) | I (none)

with x̃ = (p − p_d, e_R(R, R_d)), ``μ ẋ_d = Λ (J M⁻¹ C(q, q̇) − J̇) J̄ ẋ_d`` and
``J̄ = M⁻¹ Jᵀ Λ``. Written for one arm; batch with ``jax.vmap``.

Controller state is explicit (:class:`ControllerState`): the last commanded torque, needed by
the torque-rate limit. Order of the output stages, as on the robot: error clipping → law
(→ null-space torque clip → + C(q, q̇) q̇ if configured) → the controller's own clamp of the
change of τ − g per step (``max_delta_tau_Nm``: franka_ros, crisp, Mayr) → its output low-pass
filter (crisp) → the robot's torque-rate limiter (``torque_rate_limit_Nm_per_s``: libfranka's)
→ + g → saturation of the total τ to the actuator limits.
The robot-side controllers' laws are configurations of this one law: :mod:`nsi_jax.files.families`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..plant._mjx import mjx
from ..plant.dynamics import Terms, coriolis_times, terms
from ..plant.robot import Robot
from ..plant.target import Target
from . import damped_pinv, nullspace, rotations
from . import damping as dmp
from . import linalg as la
from .gains import Gains

PROJECTORS = ("dynamic", "kinematic", "none")
BASES = nullspace.BASIS_KINDS  # auto, cofactor, max_volume, partitioned[_scaled], orthonormal
ROTATION_ERRORS = ("axis_angle", "quaternion")
ERROR_CLIPS = ("norm", "per_axis")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static options of the law (hashable; part of the compiled function, never traced).

    Attributes:
      projector: null-space projector: "dynamic" (M Zᵀ(ZMZᵀ)⁻¹Z, dynamically consistent),
        "kinematic" (Zᵀ(ZZᵀ)⁻¹Z = I − J⁺J, what the Franka examples use) or "none" (τ₀ added
        unprojected). To switch null-space control off, set K_null = D_null = 0.
      basis: null-space basis Z (``nullspace.basis``): "auto" (cofactor for r = 1; for r ≥ 2
        "max_volume": the partitioned basis on the column split of largest |det J_m|,
        scale-free, fading only near kinematic singularities), "cofactor", "max_volume",
        "partitioned" / "partitioned_scaled" (fixed split, last r columns redundant: they fade
        or blow up where that J_m is singular, also at regular postures), "orthonormal".
        P does not depend on it except through the projector_eps fade.
      feedforward: add ``Λ ẍ_d + μ ẋ_d`` (trajectory tracking); costs a J̇ pass and two RNE passes.
      rotation_error: "axis_angle" (log map, default) or "quaternion" (Franka's vector part).
      gravity_compensation: add g (a real Franka adds g itself; exported gains never include g).
      saturate: clip the total torque to ``±robot.torque_limits``.
      torque_rate_limit_Nm_per_s: limit on the change of τ − g per second (franka_ros: 1 Nm
        per 1 ms step = 1000 Nm/s); None = off. Needs a ControllerState.
      max_position_error_m / max_rotation_error_rad: clip the norm of the position / rotation
        error (crisp: 0.1 m / 0.5 rad); None = off.
      projector_eps: damping ε of the r×r solve of the projector (see nullspace module).
      task_inertia_damping: λ in ``Λ = (J M⁻¹ Jᵀ + λ² I)⁻¹`` (feedforward and inertia-aware
        damping), keeps Λ finite at singular J; relative effect ~ λ²·|Λ| at regular postures.
      control_dt_s: control period for the rate limit [s]; None = the model timestep.
      damping_update_steps: in a closed loop (``nsi_jax.simulation.sim.rollout``, the episode
      engine,
        or :func:`control` given the step index), the inertia-aware damping matrices are
        recomputed every this many control steps and held in between (10 = 100 Hz at 1 kHz):
        they depend on the posture only, which moves little in 10 ms, and computing them (two
        matrix square roots) costs about one physics step. 1 = every step. Single calls
        without a step index (:func:`torque`, :func:`law`) always compute them fresh.
      pinv_damping: None (default): the projector is built on the null-space basis Z (above).
        A number λ ≥ 0: the robot-side form built on the damped pseudo-inverse of J instead
        (:mod:`nsi_jax.law.damped_pinv`): "kinematic" ``I − Jᵀ (J Jᵀ + λ² I)⁻¹ J`` (franka_ros2,
        Mayr's controller: λ = 0.2, which leaks into the task), "dynamic"
        ``I − Jᵀ Mx J M⁻¹`` with ``Mx = (A² + λ² I)⁻¹ A``, ``A = J M⁻¹ Jᵀ`` (crisp).
        Both equal the packages' SVD form ``V diag(σ/(σ² + λ²)) Uᵀ``.
      coriolis_compensation: add ``c = C(q, q̇) q̇`` (``Terms.c``, MuJoCo's bias force minus
        gravity) to the commanded torque before the rate limit (franka_ros2; crisp's
        ``use_coriolis_compensation``). The episode engine hands the law the plant's C q̇ (its
        ``Terms.c = qfrc_bias − g_nominal`` would also hold an unknown payload's gravity).
      max_delta_tau_Nm: limit on the change of τ − g per control step [Nm] (franka_ros 1.0,
        crisp ``max_delta_tau`` 0.5, Mayr ``delta_tau_max`` 1.0): the controller's own clamp,
        before its filter and the robot's ``torque_rate_limit_Nm_per_s``; None = off. Needs a
        ControllerState.
      error_clip: how ``max_position_error_m`` / ``max_rotation_error_rad`` clip: "norm"
        (scale the 3-vector down to the limit) or "per_axis" (clamp each component to
        ±limit, crisp's ``error_clip``).
      null_torque_limit_Nm: clamp each component of the projected null-space torque P τ₀ to
        ±this [Nm] (crisp ``nullspace.max_tau``, 5 Nm); None = off.
      torque_filter: output low-pass ``τ_cmd ← (1 − β) τ_prev + β τ_cmd`` after the
        controller's clamp and before the robot's rate limiter, β = this in (0, 1] (crisp
        ``filter.output_torque``, 0.5); None = off. Needs a ControllerState.
    """

    projector: str = "dynamic"
    basis: str = "auto"
    feedforward: bool = False
    rotation_error: str = "axis_angle"
    gravity_compensation: bool = True
    saturate: bool = True
    torque_rate_limit_Nm_per_s: float | None = None
    max_position_error_m: float | None = None
    max_rotation_error_rad: float | None = None
    projector_eps: float = nullspace.EPS_PROJECTOR
    task_inertia_damping: float = 1e-3
    control_dt_s: float | None = None
    damping_update_steps: int = 10
    pinv_damping: float | None = None
    coriolis_compensation: bool = False
    max_delta_tau_Nm: float | None = None
    error_clip: str = "norm"
    null_torque_limit_Nm: float | None = None
    torque_filter: float | None = None

    def __post_init__(self):
        for field, value, allowed in (
            ("projector", self.projector, PROJECTORS),
            ("basis", self.basis, BASES),
            ("rotation_error", self.rotation_error, ROTATION_ERRORS),
            ("error_clip", self.error_clip, ERROR_CLIPS),
        ):
            if value not in allowed:
                raise ConfigError(f"{field}: unknown value {value!r}; choose one of {allowed}")
        for field in (
            "torque_rate_limit_Nm_per_s",
            "max_position_error_m",
            "max_rotation_error_rad",
            "control_dt_s",
            "max_delta_tau_Nm",
            "null_torque_limit_Nm",
        ):
            v = getattr(self, field)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{field}: must be a positive number or None, got {v!r}")
        v = self.pinv_damping
        if v is not None and not (np.isfinite(v) and v >= 0):
            raise ConfigError(f"pinv_damping: must be a number >= 0 or None, got {v!r}")
        v = self.torque_filter
        if v is not None and not (np.isfinite(v) and 0 < v <= 1):
            raise ConfigError(f"torque_filter: must be in (0, 1] or None, got {v!r}")
        if not isinstance(self.coriolis_compensation, bool | np.bool_):
            raise ConfigError(
                f"coriolis_compensation: must be True or False, got {self.coriolis_compensation!r}"
            )
        n = self.damping_update_steps
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ConfigError(f"damping_update_steps: must be an integer >= 1, got {n!r}")
        for field in ("projector_eps", "task_inertia_damping"):
            v = getattr(self, field)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{field}: must be >= 0, got {v!r}")

    @property
    def needs_state(self) -> bool:
        """True when the law needs the previous commanded torque (rate limits, filter)."""
        return (
            self.torque_rate_limit_Nm_per_s is not None
            or self.max_delta_tau_Nm is not None
            or self.torque_filter is not None
        )


_NEEDS_STATE = (
    "torque_rate_limit_Nm_per_s / max_delta_tau_Nm / torque_filter need the previous torque: "
    "use nsi_jax.control(...) with a ControllerState, or set them to None"
)


class ControllerState(NamedTuple):
    """Explicit controller state.

    Attributes:
      tau_cmd: (n,) last commanded torque τ − g [Nm | N] (torque-rate limit).
      D_task: (6, 6) [N s/m | Nm s/rad], D_null: (n, n) [Nm s/rad] damping matrices held
        between updates (``ControllerConfig.damping_update_steps``).
      dtau_requested: (n,) the change of τ − g the controller sent the robot's rate limiter
        in its last step (after its own clamp and filter) [Nm | N]: how hard it pushed
        against that limit (a tuning loss weighs it; the limited command has no gradient).
    """

    tau_cmd: jax.Array
    D_task: jax.Array
    D_null: jax.Array
    dtau_requested: jax.Array

    @staticmethod
    def zeros(robot: Robot) -> ControllerState:
        n = robot.n
        return ControllerState(
            tau_cmd=jnp.zeros(n, robot.dtype),
            D_task=jnp.zeros((6, 6), robot.dtype),
            D_null=jnp.zeros((n, n), robot.dtype),
            dtau_requested=jnp.zeros(n, robot.dtype),
        )


def _safe_norm(v: jax.Array) -> jax.Array:
    sq = jnp.sum(v * v)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0)


def _clip_norm(v: jax.Array, limit: float | None, mode: str = "norm") -> jax.Array:
    """Scale v down to norm ``limit`` if longer (finite gradient at v = 0); mode "per_axis":
    clamp each component to ±limit instead."""
    if limit is None:
        return v
    if mode == "per_axis":
        return jnp.clip(v, -limit, limit)
    norm = _safe_norm(v)
    return v * (limit / jnp.maximum(norm, limit))


def task_error(t: Terms, target: Target, config: ControllerConfig) -> jax.Array:
    """x̃ (6,): position error p − p_d [m] and rotation error e_R [rad or sin(θ/2)], clipped."""
    mode = config.error_clip
    e_p = _clip_norm(t.p_world_ee - target.p_world_ee, config.max_position_error_m, mode)
    e_r = rotations.rotation_error(t.R_world_ee, target.R_world_ee, config.rotation_error)
    e_r = _clip_norm(e_r, config.max_rotation_error_rad, mode)
    return jnp.concatenate([e_p, e_r])


def projector(t: Terms, config: ControllerConfig) -> jax.Array:
    """(n, n) null-space projector P chosen by ``config.projector``."""
    n = t.q.shape[0]
    if config.projector == "none":
        return jnp.eye(n, dtype=t.M.dtype)
    if config.pinv_damping is not None:  # robot-side form on the damped pseudo-inverse of J
        if config.projector == "kinematic":
            return damped_pinv.projector_kinematic_damped(t.J, config.pinv_damping)
        return damped_pinv.projector_dynamic_damped(t.J, t.M, config.pinv_damping)
    Z = nullspace.basis(t.J, config.basis)
    if config.projector == "kinematic":
        return nullspace.projector_kinematic(Z, config.projector_eps)
    return nullspace.projector_dynamic(Z, t.M, config.projector_eps)


def project_null(t: Terms, config: ControllerConfig, tau0: jax.Array) -> jax.Array:
    """(n,) ``P τ₀`` with P of :func:`projector`, without forming the (n, n) matrix."""
    if config.projector == "none":
        return tau0
    if config.pinv_damping is not None:
        if config.projector == "kinematic":
            return damped_pinv.project_kinematic_damped(t.J, tau0, config.pinv_damping)
        return damped_pinv.project_dynamic_damped(t.J, t.M, tau0, config.pinv_damping)
    Z = nullspace.basis(t.J, config.basis)
    if config.projector == "kinematic":
        return nullspace.project_kinematic(Z, tau0, config.projector_eps)
    return nullspace.project_dynamic(Z, t.M, tau0, config.projector_eps)


def damping_matrices(
    t: Terms, gains: Gains, config: ControllerConfig
) -> tuple[jax.Array, jax.Array]:
    """(D_task (6, 6), D_null (n, n)) from the gains' damping modes at the current posture."""
    if gains.task_damping == "absolute":
        D_task = gains.D_task
    elif gains.task_damping == "unit_mass":
        D_task = dmp.unit_mass_damping(gains.K_task, gains.D_task)
    else:
        A = dmp.task_inverse_inertia(t.J, t.M, config.task_inertia_damping)
        D_task = dmp.inertia_damping_from_inverse(gains.K_task, A, gains.D_task)
    if gains.null_damping == "absolute":
        D_null = gains.D_null
    elif gains.null_damping == "unit_mass":
        D_null = dmp.unit_mass_damping(gains.K_null, gains.D_null)
    else:
        D_null = dmp.inertia_damping(gains.K_null, t.M, gains.D_null)
    return D_task, D_null


def held_damping_matrices(
    t: Terms,
    gains: Gains,
    config: ControllerConfig,
    state: ControllerState | None,
    step: jax.Array | None,
) -> tuple[jax.Array, jax.Array]:
    """:func:`damping_matrices`, recomputed when ``step % damping_update_steps == 0`` and
    otherwise taken from ``state``. Fresh every call when ``step`` or ``state`` is None, when
    the update period is 1, or when no side uses inertia-aware damping (nothing to save).

    ``step`` must be the same for every episode of a batch (a scan index, not a ``vmap``-ed
    value): then the update is a real branch, and the held steps skip the computation.
    """
    inertia = "inertia" in (gains.task_damping, gains.null_damping)
    n = config.damping_update_steps
    if step is None or state is None or n == 1 or not inertia:
        return damping_matrices(t, gains, config)
    return jax.lax.cond(
        step % n == 0,
        lambda: damping_matrices(t, gains, config),
        lambda: (state.D_task, state.D_null),
    )


def feedforward_force(
    t: Terms, target: Target, config: ControllerConfig, C_times: jax.Array | None
) -> jax.Array:
    """(6,) ``Λ ẍ_d + μ ẋ_d`` with ``μ ẋ_d = Λ (J M⁻¹ C J̄ ẋ_d − J̇ J̄ ẋ_d)``.

    ``C_times`` is ``C(q, q̇) J̄ ẋ_d`` (n,) from :func:`nsi_jax.plant.dynamics.coriolis_times`; None
    drops the Coriolis part (exact when q̇ = 0).
    """
    LM = la.cholesky(0.5 * (t.M + t.M.T))
    Minv_Jt = la.cho_solve(LM, t.J.T)  # (n, 6)
    A = la.matmul(t.J, Minv_Jt)
    A = 0.5 * (A + A.T) + config.task_inertia_damping**2 * jnp.eye(6, dtype=A.dtype)
    LA = la.cholesky(A)
    v = Minv_Jt @ la.cho_solve(LA, target.xdot_world_ee)  # J̄ ẋ_d (n,)
    inner = target.xddot_world_ee - t.Jdot @ v
    if C_times is not None:
        inner = inner + t.J @ la.cho_solve(LM, C_times)
    return la.cho_solve(LA, inner)


def joint_velocity_for_feedforward(t: Terms, target: Target, config: ControllerConfig):
    """(n,) ``J̄ ẋ_d``, the joint velocity C(q, q̇) acts on in μ ẋ_d."""
    A = dmp.task_inverse_inertia(t.J, t.M, config.task_inertia_damping)
    return la.spd_solve(t.M, t.J.T) @ la.spd_solve(A, target.xdot_world_ee)


def rate_limit_step(config: ControllerConfig, dt: float) -> float | None:
    """Largest change of τ − g per control step that the robot's rate limiter lets through
    [Nm]: ``torque_rate_limit_Nm_per_s`` times dt; None when there is no limiter."""
    rate = config.torque_rate_limit_Nm_per_s
    return None if rate is None else rate * dt


def _limit_change(prev: jax.Array, cmd: jax.Array, step: float) -> jax.Array:
    return prev + jnp.clip(cmd - prev, -step, step)


def law(
    t: Terms,
    gains: Gains,
    target: Target,
    config: ControllerConfig,
    torque_limits: jax.Array,
    state: ControllerState | None = None,
    C_times: jax.Array | None = None,
    dt: float = 1e-3,
    step: jax.Array | None = None,
) -> tuple[jax.Array, ControllerState]:
    """The law on precomputed terms. Returns (τ (n,), new state). See the module docstring.

    ``step``: control step index (unbatched), for the held damping matrices
    (:func:`held_damping_matrices`); None computes them fresh.
    """
    x_err = task_error(t, target, config)
    D_task, D_null = held_damping_matrices(t, gains, config, state, step)
    # matrix-vector products written out (la.matvec): fused, no per-call kernel under vmap
    F = -la.matvec(gains.K_task, x_err) - la.matvec(D_task, t.xdot_world_ee - target.xdot_world_ee)
    if config.feedforward:
        F = F + feedforward_force(t, target, config, C_times)
    tau0 = -la.matvec(gains.K_null, t.q - target.q_null) - la.matvec(D_null, t.qdot)
    tau_null = project_null(t, config, tau0)
    if config.null_torque_limit_Nm is not None:
        tau_null = jnp.clip(tau_null, -config.null_torque_limit_Nm, config.null_torque_limit_Nm)
    tau_cmd = la.matvec(t.J.T, F) + tau_null
    if config.coriolis_compensation:
        tau_cmd = tau_cmd + t.c
    if config.needs_state and state is None:
        raise ConfigError(_NEEDS_STATE)
    prev = state.tau_cmd if state is not None else jnp.zeros_like(tau_cmd)
    if config.max_delta_tau_Nm is not None:  # the controller's own clamp
        tau_cmd = _limit_change(prev, tau_cmd, config.max_delta_tau_Nm)
    if config.torque_filter is not None:
        tau_cmd = prev + config.torque_filter * (tau_cmd - prev)
    dtau_requested = tau_cmd - prev  # what reaches the robot's rate limiter
    rate_step = rate_limit_step(config, dt)
    if rate_step is not None:
        tau_cmd = _limit_change(prev, tau_cmd, rate_step)
    tau = t.g + tau_cmd if config.gravity_compensation else tau_cmd
    if config.saturate:
        lim = jnp.asarray(torque_limits, tau.dtype)
        tau = jnp.clip(tau, -lim, lim)
    return tau, ControllerState(tau_cmd, D_task, D_null, dtau_requested)


def control(
    robot: Robot,
    data: mjx.Data,
    gains: Gains,
    target: Target,
    state: ControllerState,
    config: ControllerConfig = ControllerConfig(),
    model: mjx.Model | None = None,
    step: jax.Array | None = None,
) -> tuple[jax.Array, ControllerState]:
    """One controller step at the state in ``data`` (position and velocity stages run).

    Args:
      robot: the robot (static). data: ``mjx.Data`` from :func:`nsi_jax.make_state` or
        :func:`nsi_jax.plant.physics.prepare`. gains, target, state: pytrees. config: static
        options.
      model: model override (e.g. a randomized payload), default ``robot.mjx_model``.
      step: control step index, the same for every episode of a batch (e.g. the scan index);
        with it, inertia-aware damping is updated every ``config.damping_update_steps`` steps
        and held in ``state`` in between. None: computed fresh.

    Returns:
      τ (n,) total joint torque [Nm | N] (gravity included if configured), new state.
    """
    t = terms(robot, data, model=model, with_jdot=config.feedforward)
    C_times = None
    if config.feedforward:
        v = joint_velocity_for_feedforward(t, target, config)
        C_times = coriolis_times(robot, data, v, model=model)
    dt = robot.dt if config.control_dt_s is None else config.control_dt_s
    return law(t, gains, target, config, robot.torque_limits, state, C_times, dt, step)


def torque(
    robot: Robot,
    data: mjx.Data,
    gains: Gains,
    target: Target,
    config: ControllerConfig = ControllerConfig(),
    model: mjx.Model | None = None,
) -> jax.Array:
    """τ (n,) of the null-space impedance law at the state in ``data`` (stateless).

    For the torque-rate limit use :func:`control`, which carries the previous torque.
    """
    if config.needs_state:
        raise ConfigError(_NEEDS_STATE)
    return control(robot, data, gains, target, ControllerState.zeros(robot), config, model)[0]
