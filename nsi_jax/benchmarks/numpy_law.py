"""The baseline a practitioner writes: the null-space impedance law in numpy on MuJoCo C.

One arm, one thread, float64. Per control step: ``mj_step1`` (position and velocity stages),
``mj_fullM``, ``mj_jacSite``, numpy Cholesky / solves / ``eigh`` for the inertia-aware damping
(double diagonalization), the Khatib projector ``P = I − Jᵀ Λ J M⁻¹`` with
``Λ = (J M⁻¹ Jᵀ)⁻¹``, the closed-form gravity g(q) (from MuJoCo's subtree masses and centres
of mass, identical to ``qfrc_bias`` at q̇ = 0 and to :func:`nsi_jax.plant.dynamics.gravity_torque`),
τ written to ``qfrc_applied``, then ``mj_step2`` (actuation, acceleration, integration).

:class:`NumpyLaw` computes the same law as :func:`nsi_jax.torque` for the same
:class:`nsi_jax.Gains` and :class:`nsi_jax.ControllerConfig` (no feedforward, no torque-rate
limit). The JAX dynamic projector damps its r×r solve by ``config.projector_eps`` (relative
effect ε/ρ ≈ 4e-8 at the Panda's home posture); the Khatib projector here is the undamped
(``projector_eps=0``) formula, which is what ``tests/test_cli.py`` compares at 1e-8.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from ..law.controller import ControllerConfig
from ..law.gains import Gains
from ..plant.robot import Robot

_TINY = 1e-12  # as nsi_jax.law.damping._TINY (√ of a stiffness in the unit-mass design)


def full_m(m: mujoco.MjModel, d: mujoco.MjData, out: np.ndarray) -> np.ndarray:
    """Dense joint inertia M (n, n) into ``out`` (handles both mj_fullM signatures)."""
    try:
        mujoco.mj_fullM(m, d, out)  # mujoco 3.17 bindings: (m, d, dst)
    except TypeError:  # pragma: no cover - older bindings: (m, dst, qM)
        mujoco.mj_fullM(m, out, d.qM)
    return out


def _sqrtm_spd(A: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(np.maximum(w, 0.0))) @ V.T


def _ratio_outer(zeta: np.ndarray, k: int) -> np.ndarray:
    """(k, k) ``√ξ √ξᵀ``: per-axis ratios applied as ``diag(√ξ) D₁ diag(√ξ)``
    (nsi_jax.law.damping)."""
    s = np.sqrt(np.broadcast_to(np.asarray(zeta, np.float64), (k,)))
    return np.outer(s, s)


def _clip_norm(v: np.ndarray, limit: float | None) -> np.ndarray:
    if limit is None:
        return v
    return v * (limit / max(float(np.linalg.norm(v)), limit))


def rotation_error(R: np.ndarray, R_d: np.ndarray, convention: str = "axis_angle") -> np.ndarray:
    """World-frame rotation error of ``R R_dᵀ``: axis·angle [rad] or the quaternion vector part
    (w ≥ 0, the short way), the conventions of :mod:`nsi_jax.law.rotations`."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R @ R_d.T).reshape(9))
    if q[0] < 0.0:
        q = -q
    w, u = q[0], q[1:]
    if convention == "quaternion":
        return u.copy()
    s2 = float(u @ u)
    if s2 < np.sqrt(np.finfo(np.float64).eps):
        factor = 2.0 / w * (1.0 - s2 / (3.0 * w * w))
    else:
        s = np.sqrt(s2)
        factor = 2.0 * np.arctan2(s, w) / s
    return factor * u


class NumpyLaw:
    """τ = g + Jᵀ(−K x̃ − D (ẋ − ẋ_d)) + P (−K_n (q − q_d0) − D_n q̇), saturated, in numpy.

    Args:
      robot: the robot (its ``mj_model`` is used; MuJoCo C, float64).
      gains: :class:`nsi_jax.Gains` (any damping mode); converted to float64 numpy once.
      p_d: (3,) desired end-effector position [m]; R_d: (3, 3) desired orientation.
      q_null: (n,) null-space posture q_d0 [rad].
      config: :class:`nsi_jax.ControllerConfig`; feedforward and the torque-rate limit are not
        implemented here (ValueError).
    """

    def __init__(
        self,
        robot: Robot,
        gains: Gains,
        p_d: np.ndarray,
        R_d: np.ndarray,
        q_null: np.ndarray,
        config: ControllerConfig = ControllerConfig(),
    ):
        if config.feedforward or config.torque_rate_limit_Nm_per_s is not None:
            raise ValueError("NumpyLaw: feedforward and torque_rate_limit are not implemented")
        m = robot.mj_model
        self.m, self.config, self.n = m, config, robot.n
        self.site = robot.ee_site_id
        f64 = lambda x: np.array(x, dtype=np.float64)  # noqa: E731
        self.K_task, self.D_task = f64(gains.K_task), f64(gains.D_task)
        self.K_null, self.D_null = f64(gains.K_null), f64(gains.D_null)
        self.task_mode, self.null_mode = gains.task_damping, gains.null_damping
        self.p_d, self.R_d, self.q_null = f64(p_d), f64(R_d).reshape(3, 3), f64(q_null)
        self.xdot_d = np.zeros(6)
        self.limits = f64(robot.torque_limits)
        self.lam2_I = config.task_inertia_damping**2 * np.eye(6)
        n = robot.n
        # damping constants computed once
        self.task_ratio = _ratio_outer(self.D_task, 6) if self.task_mode == "inertia" else None
        self.null_ratio = _ratio_outer(self.D_null, n) if self.null_mode == "inertia" else None
        if self.task_mode == "unit_mass":
            k = np.sqrt(np.maximum(np.diag(self.K_task), 0) + _TINY)
            self.D_task_um = np.diag(2.0 * np.broadcast_to(self.D_task, (6,)) * k)
        if self.null_mode == "unit_mass":
            k = np.sqrt(np.maximum(np.diag(self.K_null), 0) + _TINY)
            self.D_null_um = np.diag(2.0 * np.broadcast_to(self.D_null, (n,)) * k)
        # closed-form gravity tables: g_j = −a_j · ((c_j − x_j) × W_j), W_j = m_j γ
        self.dof_body = np.asarray(m.dof_bodyid, np.int64)
        self.dof_jnt = np.asarray(m.dof_jntid, np.int64)
        self.hinge = np.asarray(m.jnt_type[self.dof_jnt] == mujoco.mjtJoint.mjJNT_HINGE)
        self.all_hinge = bool(self.hinge.all())
        W = m.body_subtreemass[self.dof_body][:, None] * m.opt.gravity[None, :]  # (n, 3) [N]
        self.W = W
        self._held = None  # damping matrices held between updates (see _damping)
        # work buffers (mj_jacSite writes the two row blocks of J in place)
        self.M = np.zeros((n, n))
        self.J = np.zeros((6, n))
        self.jacp, self.jacr = self.J[:3], self.J[3:]

    def gravity(self, d: mujoco.MjData) -> np.ndarray:
        """(n,) g(q) from the position stage (subtree COMs, joint axes and anchors)."""
        a = d.xaxis[self.dof_jnt]
        r = d.subtree_com[self.dof_body] - d.xanchor[self.dof_jnt]
        W = self.W
        # a · (r × W) by components (np.cross costs more than this arithmetic on (n, 3) arrays)
        rx, ry, rz, wx, wy, wz = r[:, 0], r[:, 1], r[:, 2], W[:, 0], W[:, 1], W[:, 2]
        hinge = -(
            a[:, 0] * (ry * wz - rz * wy)
            + a[:, 1] * (rz * wx - rx * wz)
            + a[:, 2] * (rx * wy - ry * wx)
        )
        if self.all_hinge:
            return hinge
        return np.where(self.hinge, hinge, -np.sum(a * W, 1))

    def _task_damping(self, A: np.ndarray) -> np.ndarray:
        if self.task_mode == "absolute":
            return self.D_task
        if self.task_mode == "unit_mass":
            return self.D_task_um
        L = np.linalg.cholesky(A + self.lam2_I)  # A = J M⁻¹ Jᵀ (+ λ² I) = L Lᵀ
        Linv = np.linalg.inv(L)
        D1 = Linv.T @ _sqrtm_spd(L.T @ self.K_task @ L) @ Linv  # Λ-critical damping / 2
        return self.task_ratio * (D1 + D1.T)

    def _null_damping(self, M: np.ndarray) -> np.ndarray:
        if self.null_mode == "absolute":
            return self.D_null
        if self.null_mode == "unit_mass":
            return self.D_null_um
        F = np.linalg.cholesky(M)
        Finv = np.linalg.inv(F)
        D1 = F @ _sqrtm_spd(Finv @ self.K_null @ Finv.T) @ F.T  # M-critical damping / 2
        return self.null_ratio * (D1 + D1.T)

    def _damping(self, A: np.ndarray, M: np.ndarray, step: int | None):
        """(D_task, D_null); with ``step``, updated every ``config.damping_update_steps``
        steps and held in between, as nsi_jax does in a closed loop."""
        n = self.config.damping_update_steps
        if step is None or n == 1 or self._held is None or step % n == 0:
            self._held = (self._task_damping(A), self._null_damping(M))
        return self._held

    def torque(self, d: mujoco.MjData, step: int | None = None) -> np.ndarray:
        """τ (n,) at the state in ``d`` (position and velocity stages already run, e.g. by
        ``mj_step1`` or ``mj_forward``). ``step``: control step index, for held damping
        matrices (see ``ControllerConfig.damping_update_steps``); None computes them fresh."""
        cfg = self.config
        M = full_m(self.m, d, self.M)
        M = 0.5 * (M + M.T)
        mujoco.mj_jacSite(self.m, d, self.jacp, self.jacr, self.site)
        J = self.J
        q, qdot = d.qpos, d.qvel
        e_p = _clip_norm(d.site_xpos[self.site] - self.p_d, cfg.max_position_error_m)
        R = d.site_xmat[self.site].reshape(3, 3)
        e_r = _clip_norm(
            rotation_error(R, self.R_d, cfg.rotation_error), cfg.max_rotation_error_rad
        )
        x_err = np.concatenate([e_p, e_r])
        xdot = J @ qdot
        Minv_Jt = np.linalg.solve(M, J.T)  # (n, 6)
        A = J @ Minv_Jt
        A = 0.5 * (A + A.T)
        D_task, D_null = self._damping(A, M, step)
        F = -self.K_task @ x_err - D_task @ (xdot - self.xdot_d)
        tau0 = -self.K_null @ (q - self.q_null) - D_null @ qdot
        if cfg.projector == "dynamic":  # Khatib: P τ0 = τ0 − Jᵀ Λ J M⁻¹ τ0
            Ptau0 = tau0 - J.T @ np.linalg.solve(A, Minv_Jt.T @ tau0)
        elif cfg.projector == "kinematic":  # I − J⁺ J
            Ptau0 = tau0 - J.T @ np.linalg.solve(J @ J.T, J @ tau0)
        else:
            Ptau0 = tau0
        tau = J.T @ F + Ptau0
        if cfg.gravity_compensation:
            tau = tau + self.gravity(d)
        if cfg.saturate:
            tau = np.clip(tau, -self.limits, self.limits)
        return tau


def hold_target(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_d (3,), R_d (3, 3)) of the end-effector site at posture ``q`` (MuJoCo C)."""
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = q
    mujoco.mj_forward(robot.mj_model, d)
    return d.site_xpos[robot.ee_site_id].copy(), d.site_xmat[robot.ee_site_id].reshape(3, 3).copy()


def run_closed_loop(
    robot: Robot,
    gains: Gains,
    steps: int,
    config: ControllerConfig = ControllerConfig(),
    push_body: int | None = None,
    push_force_N: np.ndarray | None = None,
    push_onset: int = 200,
    push_steps: int = 100,
    warmup: int = 100,
) -> tuple[float, mujoco.MjData]:
    """Hold the pose at ``robot.q0`` for ``warmup + steps`` control steps (one ``mj_step1`` /
    law / ``mj_step2`` each) with an optional half-sine push on ``push_body`` (world force
    ``push_force_N`` at its COM from step ``push_onset`` for ``push_steps``).

    Returns (seconds of the ``steps`` timed steps, final data).
    """
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.q0
    mujoco.mj_forward(m, d)
    p_d, R_d = hold_target(robot, robot.q0)
    law = NumpyLaw(robot, gains, p_d, R_d, robot.q0, config)
    force = np.zeros(3) if push_force_N is None else np.asarray(push_force_N, np.float64)
    body = robot.ee_body_id if push_body is None else int(push_body)
    t0 = 0.0
    for k in range(warmup + steps):
        if k == warmup:
            t0 = time.perf_counter()
        mujoco.mj_step1(m, d)
        d.qfrc_applied[:] = law.torque(d, step=k)
        rel = k - push_onset
        s = np.sin(np.pi * (rel + 0.5) / push_steps) if 0 <= rel < push_steps else 0.0
        d.xfrc_applied[body, :3] = s * force
        mujoco.mj_step2(m, d)
    return time.perf_counter() - t0, d
