"""The null-space impedance law (the law of nsi_jax.law.controller) and the controller API.

* Projector identities on every robot (100 random states, float64, MJX terms).
* τ against an independent numpy implementation of the law written out below, on MuJoCo C
  terms (float64), for every option of ControllerConfig and every damping mode.
* Gradients (check_jvp + check_vjp, i.e. check_grads order 1 in both modes, on jax.jacfwd /
  jax.jacrev, plus per-entry central differences) at a generic state, zero error, near-π
  rotation error, near-singular J, isotropic stiffness and repeated generalized eigenvalues.
* vmap / jit behaviour (float32), typed configuration errors, default gains.

Compile budget: MJX is slow to compile on CPU, so each robot gets ONE jit(vmap) that returns
its terms, every projector and every τ variant at once (:func:`evaluate`), the gradient tests
share one jitted τ (:func:`grad_tau`) and the float32 tests one single and one batched jit.

Relative errors are ``max|a − b| / max(max|b|, 1)`` unless stated; tolerances are next to each
assertion with the reason. Observed maxima are printed (run with ``-s``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import FIXTURES, ROBOT_IDS, get_robot, mj_J_M, random_states
from jax.test_util import check_jvp, check_vjp

import nsi_jax
from nsi_jax import ConfigError, ControllerConfig, ControllerState, Gains, Target
from nsi_jax.law import nullspace
from nsi_jax.law.controller import law, project_null, projector

# XLA's LLVM backend optimizations make up most of MJX's compile time on CPU (a feedforward
# evaluation: ~47 s at the default level vs ~13 s at level 0) and buy nothing for the few
# evaluations a test makes (the float32 batch of 4096 runs in ~0.2 s at level 0).
JIT_OPTS = {"xla_backend_optimization_level": 0}
N_ID = 100  # states for the projector identities
N_TAU = 10  # states compared with the numpy law
TAU_ROBOTS = ("panda", "iiwa14", "panda_rail", "arm6")  # arm6: the r = 0 law (P = 0)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1.0))


def fro(a) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64)))


# ---- MuJoCo C reference terms ----------------------------------------------------------------


class MjRef:
    """M, J, g, c, pose, J̇ and C(q, q̇)·v at one state from MuJoCo's C API (float64)."""

    def __init__(self, robot: nsi_jax.Robot, q: np.ndarray, qd: np.ndarray):
        self.robot, self.q, self.qd = robot, np.asarray(q, float), np.asarray(qd, float)
        m = robot.mj_model
        self.d = d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        self.M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, self.M)
        self.J = self.jac(q)
        self.p, self.R = self.fk(q)
        self.g = self.bias(np.zeros(m.nv))
        self.c = self.bias(self.qd) - self.g
        # J̇ = d/dt J(q + t q̇) by central differences, h = 1e-6: truncation O(h²)·|J'''| ≈ 1e-12,
        # rounding ≈ 1e-16/h ≈ 1e-10 (absolute, |J| ~ 1).
        h = 1e-6
        self.Jdot = (self.jac(self.q + h * self.qd) - self.jac(self.q - h * self.qd)) / (2 * h)

    def jac(self, q):
        m, d = self.robot.mj_model, mujoco.MjData(self.robot.mj_model)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, self.robot.ee_site_id)
        return np.vstack([jp, jr])

    def fk(self, q):
        m, d = self.robot.mj_model, mujoco.MjData(self.robot.mj_model)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        s = self.robot.ee_site_id
        return d.site_xpos[s].copy(), d.site_xmat[s].reshape(3, 3).copy()

    def bias(self, u):
        """qfrc_bias(q, u) = C(q, u) u + g(q) by mj_forward."""
        m, d = self.robot.mj_model, mujoco.MjData(self.robot.mj_model)
        d.qpos[:], d.qvel[:] = self.q, u
        mujoco.mj_forward(m, d)
        return d.qfrc_bias.copy()

    def C_times(self, v):
        """C(q, q̇) v = ¼[h(q̇ + v) − h(q̇ − v)], h(u) = qfrc_bias(q, u) − g (Christoffel)."""
        return 0.25 * ((self.bias(self.qd + v) - self.g) - (self.bias(self.qd - v) - self.g))


# ---- the law in numpy (independent of nsi_jax) -------------------------------------------------


def vee(A):
    return np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])


def log_so3(E):
    """Rotation vector of E: angle from the trace, axis from the skew part (0 < θ < π)."""
    theta = np.arccos(np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0))
    return theta * vee(E) / (2.0 * np.sin(theta))


def quat_vector(E):
    """Vector part of the unit quaternion of E with w ≥ 0 (w away from 0 here)."""
    w = 0.5 * np.sqrt(1.0 + np.trace(E))
    return vee(E) / (4.0 * w)


def modal_damping(K, inertia, zeta):
    """Q diag(2ξ√k0) Qᵀ with inertia = Q Qᵀ, K = Q diag(k0) Qᵀ (generalized eigenproblem via
    L = chol(inertia), eig of L⁻¹ K L⁻ᵀ, Q = L V); ξ scalar (equal ratios)."""
    L = np.linalg.cholesky(inertia)
    Li = np.linalg.inv(L)
    k0, V = np.linalg.eigh(Li @ K @ Li.T)
    Q = L @ V
    return Q @ np.diag(2.0 * zeta * np.sqrt(k0)) @ Q.T


def np_damping(mode, K, D, inertia):
    D = np.asarray(D, float)
    if mode == "absolute":
        return D
    if mode == "unit_mass":
        return np.diag(2.0 * D * np.sqrt(np.diag(K)))
    assert np.all(D == D[0]), "the modal formula needs equal ratios"
    return modal_damping(K, inertia, D[0])


def np_law(ref: MjRef, tgt: dict, gains: Gains, cfg: ControllerConfig, tau_limits):
    """τ and τ − g of the law (nsi_jax.law.controller's docstring) written out in numpy with
    explicit inverses. Returns (τ, τ_cmd)."""
    M, J, g, q, qd = ref.M, ref.J, ref.g, ref.q, ref.qd
    n = len(q)
    Kt, Kn = np.asarray(gains.K_task, float), np.asarray(gains.K_null, float)
    Minv = np.linalg.inv(M)
    Lam = np.linalg.inv(J @ Minv @ J.T)
    e_p = ref.p - tgt["p"]
    E = ref.R @ tgt["R"].T
    e_r = log_so3(E) if cfg.rotation_error == "axis_angle" else quat_vector(E)
    if cfg.max_position_error_m is not None:
        e_p = e_p * min(1.0, cfg.max_position_error_m / np.linalg.norm(e_p))
    if cfg.max_rotation_error_rad is not None:
        e_r = e_r * min(1.0, cfg.max_rotation_error_rad / np.linalg.norm(e_r))
    x_err = np.concatenate([e_p, e_r])
    Dt = np_damping(gains.task_damping, Kt, gains.D_task, Lam)
    Dn = np_damping(gains.null_damping, Kn, gains.D_null, M)
    F = -Kt @ x_err - Dt @ (J @ qd - tgt["xdot"])
    if cfg.feedforward:
        v = Minv @ J.T @ Lam @ tgt["xdot"]  # J̄ ẋ_d
        F = F + Lam @ tgt["xddot"] + Lam @ (J @ Minv @ ref.C_times(v) - ref.Jdot @ v)
    tau0 = -Kn @ (q - tgt["q_null"]) - Dn @ qd
    if cfg.projector == "dynamic":
        P = np.eye(n) - J.T @ Lam @ J @ Minv  # Khatib
    elif cfg.projector == "kinematic":
        P = np.eye(n) - np.linalg.pinv(J) @ J
    else:
        P = np.eye(n)
    tau_cmd = J.T @ F + P @ tau0
    tau = g + tau_cmd
    if cfg.saturate:
        tau = np.clip(tau, -tau_limits, tau_limits)
    return tau, tau_cmd


# ---- random gains and targets ------------------------------------------------------------------


def random_spd(rng, k, scales):
    """S C S with C a random correlation-like SPD matrix (eigenvalues ~0.5..3) and S = diag(√s)."""
    A = rng.standard_normal((k, k))
    C = A @ A.T / k + 0.5 * np.eye(k)
    s = np.sqrt(np.broadcast_to(np.asarray(scales, float), (k,)))
    return s[:, None] * C * s[None, :]


def make_gains(robot: nsi_jax.Robot, seed: int) -> dict[str, Gains]:
    """Gains of each damping mode (full SPD stiffness everywhere), in robot.dtype."""
    rng = np.random.default_rng(seed)
    n, dt = robot.n, robot.dtype
    Kt = random_spd(rng, 6, [400.0] * 3 + [20.0] * 3)
    Dt = random_spd(rng, 6, [40.0] * 3 + [2.0] * 3)
    Kn = random_spd(rng, n, 10.0)
    Dn = random_spd(rng, n, 1.0)

    def G(Kt, Dt, Kn, Dn, mode):
        a = functools.partial(jnp.asarray, dtype=dt)
        return Gains(a(Kt), a(Dt), a(Kn), a(Dn), task_damping=mode, null_damping=mode)

    return {
        "absolute": G(Kt, Dt, Kn, Dn, "absolute"),
        "unit_mass": G(Kt, rng.uniform(0.5, 1.5, 6), Kn, rng.uniform(0.5, 1.5, n), "unit_mass"),
        "inertia": G(Kt, np.full(6, 0.7), Kn, np.full(n, 0.9), "inertia"),
        "stiff": G(10 * Kt, Dt, 10 * Kn, Dn, "absolute"),  # hits the torque limits
    }


def make_targets(robot, refs_q, rng) -> dict[str, np.ndarray]:
    """Target pose = FK at a perturbed q (generic rotation error), random q_null, ẋ_d, ẍ_d."""
    ps, Rs = [], []
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    for q in refs_q:
        d.qpos[:] = q + rng.normal(0.0, 0.25, robot.n)
        mujoco.mj_forward(m, d)
        ps.append(d.site_xpos[robot.ee_site_id].copy())
        Rs.append(d.site_xmat[robot.ee_site_id].reshape(3, 3).copy())
    B = len(refs_q)
    return {
        "p": np.array(ps),
        "R": np.array(Rs),
        "q_null": refs_q + rng.normal(0.0, 0.3, (B, robot.n)),
        "xdot": rng.normal(0.0, 0.3, (B, 6)),
        "xddot": rng.normal(0.0, 0.5, (B, 6)),
    }


def as_target(t: dict, dtype) -> Target:
    a = functools.partial(jnp.asarray, dtype=dtype)
    return Target(a(t["p"]), a(t["R"]), a(t["q_null"]), a(t["xdot"]), a(t["xddot"]))


def target_i(t: dict, i: int) -> dict:
    return {k: v[i] for k, v in t.items()}


# ---- one compiled evaluation per robot (float64) ----------------------------------------------

EXACT = {"saturate": False, "projector_eps": 0.0, "task_inertia_damping": 0.0}
VARIANTS: dict[str, tuple[ControllerConfig, str]] = {
    "main": (ControllerConfig(**EXACT), "absolute"),
    "kinematic": (ControllerConfig(**EXACT, projector="kinematic"), "absolute"),
    "none": (ControllerConfig(**EXACT, projector="none"), "absolute"),
    "quaternion": (ControllerConfig(**EXACT, rotation_error="quaternion"), "absolute"),
    "unit_mass": (ControllerConfig(**EXACT), "unit_mass"),
    "inertia": (ControllerConfig(**EXACT), "inertia"),
    "feedforward": (ControllerConfig(**EXACT, feedforward=True), "absolute"),
    "saturate": (ControllerConfig(**{**EXACT, "saturate": True}), "stiff"),
    "clip": (
        ControllerConfig(**EXACT, max_position_error_m=0.02, max_rotation_error_rad=0.05),
        "absolute",
    ),
}
# Variants evaluated through nsi_jax.torque (the full MJX pipeline); the others call
# controller.law on the already computed terms, which is what torque does after terms() (one
# MJX trace per variant would double the compile time of evaluate_fn).
TORQUE_VARIANTS = ("main", "feedforward")
RATE = 1000.0  # Nm/s; with the model timestep 1 ms the step is exactly 1.0 Nm
RATE_CFG = ControllerConfig(**EXACT, torque_rate_limit_Nm_per_s=RATE)


def variants_for(robot_id: str) -> tuple[str, ...]:
    if robot_id == "panda":
        return tuple(VARIANTS)
    if robot_id == "panda_rail":  # r = 2: the projector- and inertia-dependent variants
        return ("main", "kinematic", "inertia")
    return ("main",)


def kinds_for(r: int) -> tuple[str, ...]:
    kinds = ("auto", "partitioned", "partitioned_scaled", "orthonormal")
    return (*kinds, "cofactor") if r == 1 else kinds


@functools.cache
def evaluate_fn(robot_id: str):
    """jit(vmap) of everything the float64 tests need at one state: MJX terms, every basis and
    projector, every τ variant (nsi_jax.torque for TORQUE_VARIANTS, controller.law on the same
    terms for the others) and one rate-limited nsi_jax.control step."""
    robot = get_robot(robot_id, "float64")
    kinds = kinds_for(robot.r)

    def one(q, qd, target, tau_prev, gains):
        d = nsi_jax.make_state(robot, q, qd)
        t = nsi_jax.terms(robot, d, with_jdot=False)
        Z = {k: nullspace.basis(t.J, k) for k in kinds}
        out = {
            "terms": t,
            "Z": Z,
            "P_exact": {k: nullspace.projector_dynamic(z, t.M, 0.0) for k, z in Z.items()},
            "P_eps": {k: nullspace.projector_dynamic(z, t.M) for k, z in Z.items()},
            "P_kin": {k: nullspace.projector_kinematic(z, 0.0) for k, z in Z.items()},
            "P_khatib": nullspace.projector_khatib(t.J, t.M),
            "P_ctrl": {
                k: projector(t, ControllerConfig(basis=k, projector_eps=0.0)) for k in kinds
            },
            "P_ctrl_default": projector(t, ControllerConfig()),
            "tau": {},
        }
        for name in variants_for(robot_id):
            cfg, gk = VARIANTS[name]
            if name in TORQUE_VARIANTS:
                out["tau"][name] = nsi_jax.torque(robot, d, gains[gk], target, cfg)
            else:  # the same law on the same terms: torque = law ∘ terms (controller.control)
                out["tau"][name] = law(t, gains[gk], target, cfg, robot.torque_limits)[0]
        if robot_id == "panda":
            out["rate"] = nsi_jax.control(
                robot,
                d,
                gains["absolute"],
                target,
                ControllerState.zeros(robot)._replace(tau_cmd=tau_prev),
                RATE_CFG,
            )
        return out

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None)), compiler_options=JIT_OPTS)


@functools.cache
def evaluate(robot_id: str):
    """Inputs, MuJoCo references (first N_TAU states), numpy τ and the JAX outputs, float64."""
    with jax.enable_x64(True):
        robot = get_robot(robot_id, "float64")
        q, qd = random_states(robot, N_ID, seed=11)
        rng = np.random.default_rng(12)
        targets = make_targets(robot, q, rng)
        gains = make_gains(robot, seed=13)
        refs = [MjRef(robot, q[i], qd[i]) for i in range(N_TAU)]
        lim = np.asarray(robot.torque_limits, float)
        np_tau = {
            name: [
                np_law(
                    refs[i], target_i(targets, i), gains[VARIANTS[name][1]], VARIANTS[name][0], lim
                )
                for i in range(N_TAU)
            ]
            for name in variants_for(robot_id)
        }
        # previous torques for the rate limit: the law's τ − g ± up to 3 Nm, rounded to 1/1024
        # so that τ_prev ± 1.0 is exact in binary floating point.
        tau_prev = np.zeros((N_ID, robot.n))
        if "main" in np_tau:
            cmd = np.array([c for _, c in np_tau["main"]])
            tau_prev[:N_TAU] = np.round((cmd + rng.uniform(-3, 3, cmd.shape)) * 1024) / 1024
        fn = evaluate_fn(robot_id)
        out = fn(q, qd, as_target(targets, jnp.float64), tau_prev, gains)
        out = jax.tree.map(np.asarray, out)
        return {
            "robot": robot,
            "q": q,
            "qd": qd,
            "targets": targets,
            "gains": gains,
            "refs": refs,
            "np_tau": np_tau,
            "tau_prev": tau_prev,
            "out": out,
            "fn": fn,
        }


# ---- 1. projector identities -------------------------------------------------------------------


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_projector_identities(robot_id):
    ev = evaluate(robot_id)
    out, robot = ev["out"], ev["robot"]
    t = out["terms"]
    r, n = robot.r, robot.n
    worst: dict[str, float] = {}

    def note(key, value):
        worst[key] = max(worst.get(key, 0.0), value)

    for i in range(N_ID):
        J, M, PK = t.J[i], t.M[i], out["P_khatib"][i]
        Minv = np.linalg.inv(M)
        P1_ref = np.eye(n) - np.linalg.pinv(J) @ J  # kinematic projector onto null(J)
        for kind in kinds_for(r):
            Z, P = out["Z"][kind][i], out["P_exact"][kind][i]
            assert Z.shape == (r, n)
            if r == 0:
                # r = 0: no null space; the projectors are exactly zero (no rounding).
                assert np.all(P == 0.0) and np.all(out["P_eps"][kind][i] == 0.0)
                assert np.all(out["P_ctrl"][kind][i] == 0.0)
                continue
            note("JZt", fro(J @ Z.T) / (fro(J) * fro(Z)))
            s = np.linalg.svd(Z, compute_uv=False)
            note("Z_rank", 1.0 / (s[-1] / s[0]))  # 1/normalized smallest singular value
            # span(Z) = null(J): its kinematic projector equals I − J⁺J (numpy SVD).
            note("span", rel(out["P_kin"][kind][i], P1_ref))
            note("P2", fro(P @ P - P) / fro(P) ** 2)
            note("JMinvP", fro(J @ Minv @ P) / (fro(J) * fro(Minv) * fro(P)))
            note("PJt", fro(P @ J.T) / (fro(P) * fro(J)))
            note("P_vs_khatib", fro(P - PK) / fro(PK))
            note("ctrl_vs_khatib", fro(out["P_ctrl"][kind][i] - PK) / fro(PK))
        if r == 0:
            # Khatib's form is zero only up to rounding when n = m.
            note("khatib_r0", fro(PK))
            assert np.all(out["P_ctrl_default"][i] == 0.0)
    print(f"\n{robot_id} identities (max over {N_ID} states):", worst)
    if r == 0:
        # I − JᵀΛJM⁻¹ with J square: rounding of a 6×6 solve with cond(Λ) ≲ 1e6 -> 1e-8.
        assert worst["khatib_r0"] < 1e-8, worst
        return
    # J Zᵀ = 0: residual of one LU solve / the cofactor expansion, relative to |J||Z|; the
    # observed maximum is ~1e-14, 1e-10 leaves room for cond(J_m) up to ~1e6.
    assert worst["JZt"] < 1e-10, worst
    # full rank: normalized smallest singular value of Z above 1e-6 (r = 1: trivially 1) ...
    assert worst["Z_rank"] < 1e6, worst
    # ... and rows spanning the whole null space: same kinematic projector as numpy's pinv,
    # 1e-8 (conditioning of J at random states, cond ≲ 1e4, times eps).
    assert worst["span"] < 1e-8, worst
    # exact (ε = 0) dynamically consistent projector: idempotent, J M⁻¹ P = 0, P Jᵀ = 0 and
    # equal to Khatib's form for every basis; 1e-8 relative (float64 solves with cond(ZMZᵀ),
    # cond(Λ) ≲ 1e8 at random states; observed values are printed above).
    for key in ("P2", "JMinvP", "PJt", "P_vs_khatib", "ctrl_vs_khatib"):
        assert worst[key] < 1e-8, (key, worst)


@pytest.mark.parametrize("robot_id", ["panda", "iiwa14", "panda_rail"])
def test_projector_default_eps(robot_id):
    """Default projector_eps = 1e-10: still J M⁻¹ P = 0 and P Jᵀ = 0 (ε only rescales inside
    the null space); the distance from Khatib's form is the documented fade: for r = 1 exactly
    P_ε = P·ρ/(ρ + ε), ρ = z M zᵀ / (tr M / n); for any r at most ~ε/ρ_min."""
    ev = evaluate(robot_id)
    out, robot = ev["out"], ev["robot"]
    t = out["terms"]
    n = robot.n
    eps = nullspace.EPS_PROJECTOR
    worst = {"cons": 0.0, "fade_formula": 0.0, "err/bound": 0.0, "ctrl_vs_auto": 0.0}
    ctrl_err = []
    for i in range(N_ID):
        J, M, PK = t.J[i], t.M[i], out["P_khatib"][i]
        Minv = np.linalg.inv(M)
        for kind in kinds_for(robot.r):
            Z, P = out["Z"][kind][i], out["P_eps"][kind][i]
            worst["cons"] = max(
                worst["cons"],
                fro(J @ Minv @ P) / (fro(J) * fro(Minv) * fro(P)),
                fro(P @ J.T) / (fro(P) * fro(J)),
            )
            rho = np.linalg.eigvalsh(Z @ M @ Z.T)[0] / (np.trace(M) / n)
            if robot.r == 1:
                worst["fade_formula"] = max(worst["fade_formula"], rel(P, PK * rho / (rho + eps)))
            # deviation beyond the exact projector's own rounding (cond(Λ) up to 1e7 at some
            # random states makes Khatib's form differ from P_exact by up to ~1e-10)
            err = fro(P - PK) / fro(PK) - fro(out["P_exact"][kind][i] - PK) / fro(PK)
            worst["err/bound"] = max(worst["err/bound"], err / (eps / rho))
        ctrl_err.append(fro(out["P_ctrl_default"][i] - PK) / fro(PK))
        worst["ctrl_vs_auto"] = max(
            worst["ctrl_vs_auto"], rel(out["P_ctrl_default"][i], out["P_eps"]["auto"][i])
        )
    ctrl_err = np.array(ctrl_err)
    print(
        f"\n{robot_id} default eps: {worst}; controller P vs Khatib: median "
        f"{np.median(ctrl_err):.1e}, max {ctrl_err.max():.1e}, "
        f"{np.mean(ctrl_err < 1e-8):.0%} of states below 1e-8"
    )
    assert worst["cons"] < 1e-10  # ε does not break J M⁻¹ P = 0, P Jᵀ = 0 (rounding only)
    assert worst["fade_formula"] < 1e-8  # the r = 1 identity, to float64 solve accuracy
    # any r: |P_ε − P| / |P| ≲ ε/ρ_min (r = 1: exactly ε/(ρ + ε) ≤ ε/ρ; r = 2: observed ≤ 1.7
    # from the conditioning of Z M Zᵀ), asserted with a factor 3.
    assert worst["err/bound"] < 3.0
    # the controller's default projector is nullspace.projector_dynamic on the auto basis.
    assert worst["ctrl_vs_auto"] < 1e-12


def test_default_projector_regular_postures_r2():
    """r = 2 (panda_rail): where J is far from singular (σ_min(J) > 0.1) the controller's
    default projector (auto = max-volume basis) equals Khatib's to 1e-8 (exact: no fade
    there, and the ε damping on a basis of size 32 is ~1e-12; measured max 3.2e-12; the
    orthonormal basis with the same ε stays within 5e-9; the old default, partitioned_scaled,
    was 81 % off at some)."""
    ev = evaluate("panda_rail")
    out, t = ev["out"], ev["out"]["terms"]
    bad = []
    for i in range(N_ID):
        J, PK = t.J[i], out["P_khatib"][i]
        s_min = np.linalg.svd(J, compute_uv=False)[-1]
        err = fro(out["P_ctrl_default"][i] - PK) / fro(PK)
        if s_min > 0.1 and err > 1e-8:
            bad.append(
                (
                    i,
                    f"err {err:.2g}",
                    f"σmin(J) {s_min:.2g}",
                    f"|det J_m| {abs(np.linalg.det(J[:, :6])):.1e}",
                )
            )
    assert not bad, bad


# ---- r ≥ 2: the default projector on panda_rail (r = 2) and panda_xyrail (r = 3) -----------
# Terms from MuJoCo's C API (no MJX compile for the 9-DOF fixture, which is not in ROBOT_IDS);
# ONE jit(vmap) per shape returns the controller's default P, P τ₀ and their gradients.

R3_ID = "panda_xyrail"  # 9 DOF, r = 3


@functools.cache
def xyrail() -> nsi_jax.Robot:
    return nsi_jax.load_robot(str(FIXTURES / R3_ID))


def np_khatib(J, M):
    """I − Jᵀ (J M⁻¹ Jᵀ)⁻¹ J M⁻¹ with explicit numpy inverses."""
    Minv = np.linalg.inv(M)
    return np.eye(M.shape[0]) - J.T @ np.linalg.inv(J @ Minv @ J.T) @ J @ Minv


def bare_terms(J: jax.Array, M: jax.Array) -> nsi_jax.Terms:
    """Terms with only J and M set (all the projector reads)."""
    n = J.shape[1]
    z = functools.partial(jnp.zeros, dtype=J.dtype)
    return nsi_jax.Terms(
        q=z(n), qdot=z(n), M=M, J=J, g=z(n), c=z(n), p_world_ee=z(3),
        R_world_ee=jnp.eye(3, dtype=J.dtype), xdot_world_ee=z(6), Jdot=z((6, n)),
        Jdot_qdot=z(6),
    )  # fmt: skip


@functools.cache
def default_null_fn():
    """jit(vmap) of the default ControllerConfig's P, P τ₀ and the gradients (rev) wrt J and
    M of ⟨W, P⟩ and w·(P τ₀) (W, w fixed random weights): one forward trace, two pullbacks.
    Retraced per shape (n = 8, 9; the batch is always N_ID)."""
    cfg = ControllerConfig()

    def one(J, M, tau0, W, w):
        def f(J, M):
            t = bare_terms(J, M)
            return projector(t, cfg), project_null(t, cfg, tau0)

        (P, Ptau), pullback = jax.vjp(f, J, M)
        zP, zt = jnp.zeros_like(P), jnp.zeros_like(Ptau)
        return {"P": P, "Ptau": Ptau, "dP": pullback((W, zt)), "dPtau": pullback((zP, w))}

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None, None)), compiler_options=JIT_OPTS)


def default_null(Js, Ms, seed=0):
    """Evaluate :func:`default_null_fn` on stacked J (B, 6, n), M (B, n, n), B ≤ N_ID (padded
    to N_ID: one compile per n), float64; τ₀ (B, n), W and w are random (fixed seed).
    Returns (numpy outputs, τ₀, W, w)."""
    rng = np.random.default_rng(seed)
    B, _, n = Js.shape
    tau0, W, w = rng.normal(size=(B, n)), rng.normal(size=(n, n)), rng.normal(size=n)
    pad = [(0, N_ID - B)] + [(0, 0)] * 2
    args = np.pad(Js, pad, mode="edge"), np.pad(Ms, pad, mode="edge"), np.pad(tau0, pad[:2])
    with jax.enable_x64(True):
        out = default_null_fn()(*args, W, w)
        return jax.tree.map(lambda x: np.asarray(x)[:B], out), tau0, W, w


def test_default_projector_regular_postures_r3():
    """r = 3 (panda_xyrail, 9 DOF): at 100 random postures, wherever σ_min(J) > 0.1, the
    controller's default P equals Khatib's (explicit numpy inverses) within 1e-8 relative
    (Frobenius), and P τ₀ = P·τ₀ (1e-12: the same formula without forming P). Expected:
    the ε damping ε/(K²κ) ~ 1e-11 at most (K = 32 the basis size, κ: smallest over mean
    eigenvalue of M, ~0.008 here); measured max 4.6e-12."""
    robot = xyrail()
    q, _ = random_states(robot, N_ID, seed=11)
    Js, Ms = map(np.stack, zip(*(mj_J_M(robot, qi) for qi in q), strict=True))
    out, tau0, _, _ = default_null(Js, Ms)
    errs, checked = [], 0
    for i in range(N_ID):
        s_min = np.linalg.svd(Js[i], compute_uv=False)[-1]
        PK = np_khatib(Js[i], Ms[i])
        err = fro(out["P"][i] - PK) / fro(PK)
        assert rel(out["Ptau"][i], out["P"][i] @ tau0[i]) < 1e-12
        if s_min > 0.1:
            checked += 1
            errs.append(err)
            assert err < 1e-8, (i, err, s_min)
    print(f"\nr = 3: P vs Khatib at {checked} postures with σ_min > 0.1: max {max(errs):.1e}")
    assert checked >= 50  # the random postures are mostly regular (measured: 96 of 100)


def singular_jacobians(n: int, J_reg: np.ndarray) -> dict[str, np.ndarray]:
    """Exactly singular 6×n Jacobians: rank 5 (a zero row: every 6×6 minor is exactly 0, so
    the basis is exactly Z = 0), J = 0, rank 5 and rank 4 (products of random factors: minors
    at rounding level), and the regular J_reg."""
    rng = np.random.default_rng(n)
    zero_row = J_reg.copy()
    zero_row[2] = 0.0
    return {
        "zero_row": zero_row,
        "zero": np.zeros((6, n)),
        "rank5": rng.normal(size=(6, 5)) @ rng.normal(size=(5, n)),
        "rank4": rng.normal(size=(6, 4)) @ rng.normal(size=(4, n)),
        "regular": J_reg,
    }


@pytest.mark.parametrize("robot_id", ["panda_rail", R3_ID])
def test_default_projector_finite_at_singular(robot_id):
    """r = 2 and r = 3: the default P and P τ₀ and the gradients of a scalar of each wrt J
    and M are finite at exactly singular J (rank 5, rank 4, Z = 0); P has faded there
    (|P| < 1e-6; exactly 0 when Z = 0). At a regular J the gradients are checked
    against central differences along a random direction (h = 1e-6: truncation ~h²·|f⁽³⁾|
    ≈ 1e-12, rounding ~1e-16/h ≈ 1e-10; asserted to 1e-6 relative)."""
    robot = xyrail() if robot_id == R3_ID else get_robot(robot_id)
    n = robot.n
    # a generic posture: at q0 (symmetric) several maximal minors tie, so the max-volume
    # split can differ between J ± h ΔJ, and the ε damping (~1e-12 relative) differs between
    # the two bases: a jump that a central difference with h = 1e-6 magnifies to ~1e-6.
    J_reg, M = mj_J_M(robot, random_states(robot, 1, seed=5)[0][0])
    cases = singular_jacobians(n, J_reg)
    names = list(cases)
    rng = np.random.default_rng(1)
    dJ, dM = rng.normal(size=(6, n)), rng.normal(size=(n, n))
    dM = dM + dM.T
    h = 1e-6
    Js = np.stack([*cases.values(), J_reg + h * dJ, J_reg - h * dJ, J_reg, J_reg])
    Ms = np.stack([M] * (len(names) + 2) + [M + h * dM, M - h * dM])
    out, tau0, W, w = default_null(Js, Ms)
    for leaf in jax.tree.leaves(out):
        assert np.all(np.isfinite(leaf))
    for i, name in enumerate(names):
        if name == "regular":
            continue
        assert np.abs(out["P"][i]).max() < 1e-6, (name, np.abs(out["P"][i]).max())
        assert np.abs(out["Ptau"][i]).max() < 1e-6 * np.abs(tau0[i]).max(), name
        if name in ("zero_row", "zero"):
            assert not np.any(out["P"][i]) and not np.any(out["Ptau"][i]), name
    # the same τ₀ at every finite-difference point: rows k.. of tau0 differ, so use P·τ₀ of
    # row i_reg's τ₀ for both scalars (P is returned; P τ₀ = P·τ₀ checked in the r = 3 test)
    i_reg, k = names.index("regular"), len(names)
    sP = [np.sum(W * out["P"][j]) for j in range(k, k + 4)]
    sPtau = [np.dot(w, out["P"][j] @ tau0[i_reg]) for j in range(k, k + 4)]
    for key, s in (("dP", sP), ("dPtau", sPtau)):
        gJ, gM = out[key][0][i_reg], out[key][1][i_reg]
        for g, d, (plus, minus) in ((gJ, dJ, s[0:2]), (gM, dM, s[2:4])):
            fd = (plus - minus) / (2 * h)
            assert abs(np.sum(g * d) - fd) < 1e-6 * max(abs(fd), 1.0), (key, np.sum(g * d), fd)


# ---- 2. τ against the numpy law --------------------------------------------------------------


@pytest.mark.parametrize("robot_id", TAU_ROBOTS)
def test_torque_matches_numpy_law(robot_id):
    ev = evaluate(robot_id)
    worst = {}
    for name in variants_for(robot_id):
        for i in range(N_TAU):
            got = ev["out"]["tau"][name][i]
            want = ev["np_tau"][name][i][0]
            assert np.all(np.isfinite(got))
            worst[name] = max(worst.get(name, 0.0), rel(got, want))
    print(f"\n{robot_id} τ vs numpy (max rel over {N_TAU} states):", worst)
    # 1e-8 relative: both sides float64; explicit inverses vs Cholesky solves with cond(Λ),
    # cond(M) ≲ 1e6 give ~1e-12; the feedforward variant also carries the central-difference
    # J̇ (absolute error ≈ 1e-10, see MjRef) and is held to 1e-6.
    for name, err in worst.items():
        assert err < (1e-6 if name == "feedforward" else 1e-8), (name, worst)


def test_numpy_reference_is_meaningful():
    """Guards on the test inputs: generic rotation errors (away from 0 and π), the saturation
    and clipping branches are really exercised, feedforward and projector variants differ."""
    ev = evaluate("panda")
    robot, targets = ev["robot"], ev["targets"]
    for i in range(N_TAU):
        ref = ev["refs"][i]
        theta = np.linalg.norm(log_so3(ref.R @ targets["R"][i].T))
        assert 0.05 < theta < 2.8
        e_p = np.linalg.norm(ref.p - targets["p"][i])
        assert e_p > 0.02 and theta > 0.05  # clipping active in "clip"
    sat_cfg, sat_gains = VARIANTS["saturate"]
    raw_cfg = dataclasses.replace(sat_cfg, saturate=False)
    lim = np.asarray(robot.torque_limits, float)
    raw = np.array(
        [
            np_law(ev["refs"][i], target_i(targets, i), ev["gains"][sat_gains], raw_cfg, lim)[0]
            for i in range(N_TAU)
        ]
    )
    clipped = np.abs(raw) > lim
    assert clipped.any() and (~clipped).any(), "saturation must bind on some, not all, joints"
    got = ev["out"]["tau"]["saturate"][:N_TAU]
    # clipped entries are exactly ±limit (jnp.clip returns the bound itself)
    np.testing.assert_array_equal(got[clipped], (np.sign(raw) * lim)[clipped])
    taus = {k: np.array([t for t, _ in v]) for k, v in ev["np_tau"].items()}
    for name in ("kinematic", "none", "quaternion", "unit_mass", "inertia", "feedforward", "clip"):
        assert rel(taus[name], taus["main"]) > 1e-3, name  # each option changes τ


def test_torque_rate_limit_via_control():
    ev = evaluate("panda")
    robot, out = ev["robot"], ev["out"]
    step = RATE * robot.dt
    assert step == 1.0
    tau_prev = ev["tau_prev"].copy()
    g = out["terms"].g
    law_cmd = out["tau"]["main"] - g  # the unlimited commanded torque τ − g
    np_cmd = np.array([c for _, c in ev["np_tau"]["main"]])
    tau, state = out["rate"]
    cmd = state.tau_cmd
    d = cmd[:N_TAU] - tau_prev[:N_TAU]
    # |τ_cmd − τ_prev| ≤ rate·dt with no tolerance (τ_prev dyadic, step 1.0: exact arithmetic).
    assert np.all(np.abs(d) <= step)
    assert np.any(np.abs(d) == step) and np.any(np.abs(d) < step)  # binding and not binding
    expected = tau_prev[:N_TAU] + np.clip(np_cmd - tau_prev[:N_TAU], -step, step)
    assert rel(cmd[:N_TAU], expected) < 1e-8  # law vs numpy, 1e-8 as in the τ test
    # the state carries τ − g; τ = g + τ_cmd (saturation off): one rounding of the sum.
    np.testing.assert_allclose(tau - g, cmd, rtol=0, atol=1e-12 * max(1.0, np.abs(tau).max()))
    # carrying the state: after ≤ 3 more steps (|τ_prev − law| ≤ 3 Nm) the law is reached.
    with jax.enable_x64(True):
        for _ in range(3):
            nxt = ev["fn"](
                ev["q"], ev["qd"], as_target(ev["targets"], jnp.float64), cmd, ev["gains"]
            )
            new = np.asarray(nxt["rate"][1].tau_cmd)
            assert np.all(np.abs(new[:N_TAU] - cmd[:N_TAU]) <= step)
            cmd = new
    # reached: equal to the unlimited law up to rounding of τ_prev + (law − τ_prev), 1e-12.
    np.testing.assert_allclose(cmd[:N_TAU], law_cmd[:N_TAU], rtol=0, atol=1e-12 * 100)


# ---- 3. gradients ----------------------------------------------------------------------------

GRAD_CFG = ControllerConfig(saturate=False)  # defaults otherwise: dynamic P, ε = 1e-10, λ = 1e-3
# Gains enter in these units (K_task = 100·kt, K_null = 10·kn) so that in the joint check of
# all arguments every block moves τ by tens of Nm per unit step (a 10 % error in the gain
# derivatives is then as visible as one in the state derivatives).
KT_UNIT, KN_UNIT = 100.0, 10.0
NULL_XI = 0.8
Q_SINGULAR = np.array([0.2, 0.3, -0.1, -0.4614625769187048, 0.4, 1.5, 0.3])  # σ_min(J) ≈ 5e-4


@functools.cache
def grad_tau():
    """Panda (float64) τ(q, q̇, kt, ξ_task, kn, p_d, R_d, q_null) jitted, and ONE jitted function
    returning its forward-mode (jax.jacfwd) and reverse-mode (jax.jacrev) Jacobians w.r.t. the
    first five arguments. Every gradient scenario shares these two compiles."""
    robot = get_robot("panda", "float64")

    def tau(q, qd, kt, xi, kn, p_d, R_d, q_null):
        gains = Gains(
            K_task=KT_UNIT * kt,
            D_task=xi,
            K_null=KN_UNIT * kn,
            D_null=jnp.full(robot.n, NULL_XI, jnp.float64),
            task_damping="inertia",
            null_damping="inertia",
        )
        z6 = jnp.zeros(6, jnp.float64)
        target = Target(p_d, R_d, q_null, z6, z6)
        return nsi_jax.torque(robot, nsi_jax.make_state(robot, q, qd), gains, target, GRAD_CFG)

    argnums = (0, 1, 2, 3, 4)
    jacs = jax.jit(
        lambda *a: (jax.jacfwd(tau, argnums)(*a), jax.jacrev(tau, argnums)(*a)),
        compiler_options=JIT_OPTS,
    )
    return robot, jax.jit(tau, compiler_options=JIT_OPTS), jacs


def expm_so3(v):
    th = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / th
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def grad_scenario(name: str):
    """(args (q, q̇, kt, ξ, kn), fixed (p_d, R_d, q_null)) in numpy float64."""
    robot = get_robot("panda", "float64")
    rng = np.random.default_rng(21)
    q = random_states(robot, 1, seed=22)[0][0]
    qd = rng.uniform(-0.5, 0.5, robot.n)
    kt = random_spd(rng, 6, [4.0] * 3 + [0.2] * 3)
    xi = rng.uniform(0.6, 1.2, 6)
    kn = random_spd(rng, robot.n, 1.0)
    ref = MjRef(robot, q, qd)
    p_d, R_d = ref.fk(q + rng.normal(0.0, 0.2, robot.n))
    q_null = q + rng.normal(0.0, 0.2, robot.n)
    if name == "zero_error":
        p_d, R_d, q_null = ref.p, ref.R, q.copy()
    elif name == "near_pi":
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R_d = expm_so3(-(np.pi - 1e-3) * axis) @ ref.R  # R R_dᵀ: angle π − 1e-3
        # the trace-based numpy log loses digits near π (dθ ≈ 1e-16/(π − θ) → 1e-9 relative)
        assert abs(np.linalg.norm(log_so3(ref.R @ R_d.T)) - (np.pi - 1e-3)) < 1e-7
    elif name == "near_singular":
        q = Q_SINGULAR.copy()
        ref = MjRef(robot, q, qd)
        assert np.linalg.svd(ref.J, compute_uv=False)[-1] < 1e-3
        p_d, R_d = ref.fk(q + rng.normal(0.0, 0.05, robot.n))
    elif name == "isotropic":
        kt, kn = 3.0 * np.eye(6), np.eye(robot.n)  # K_task = 300 I, K_null = 10 I
        xi = np.ones(6)
    elif name == "repeated":
        # K_task = c Λ(q), K_null = c' M(q): the generalized eigenproblems K v = λ Λ v and
        # K v = λ M v then have ONE eigenvalue of multiplicity 6 resp. 7 (isotropic K does not
        # give repeated generalized eigenvalues at a generic posture).
        Lam = np.linalg.inv(ref.J @ np.linalg.solve(ref.M, ref.J.T))
        kt = 3.0 * Lam / np.abs(Lam).max()
        kn = ref.M / np.abs(ref.M).max()
        xi = np.ones(6)
    else:
        assert name == "generic"
    return (q, qd, kt, xi, kn), (p_d, R_d, q_null)


GRAD_SCENARIOS = ("generic", "zero_error", "near_pi", "near_singular", "isotropic", "repeated")


def contract(jac, tangents):
    """Σ_k J_k · t_k for per-argument Jacobians J_k of shape (n, *shape_k)."""
    return sum(
        np.tensordot(np.asarray(J), np.asarray(t), axes=np.ndim(t))
        for J, t in zip(jac, tangents, strict=True)
    )


@pytest.mark.parametrize("scenario", GRAD_SCENARIOS)
def test_gradients(scenario):
    """check_grads(order=1, modes=("fwd", "rev")) is check_jvp + check_vjp with jax.jvp /
    jax.vjp of τ; they are called here with the JVP / VJP given by the jitted jax.jacfwd /
    jax.jacrev of τ (the same derivatives; compiler_options can only be set on a top-level jit,
    so jax.jvp of a jitted τ cannot reuse the cheap compile). The random tangents cover all
    arguments jointly; a per-column central-difference check isolates each block."""
    with jax.enable_x64(True):
        robot, tau, jacs = grad_tau()
        args, fixed = grad_scenario(scenario)

        def f(*a):
            return tau(*a, *fixed)

        y = np.asarray(f(*args))
        assert np.all(np.isfinite(y))
        jf, jr = jacs(*args, *fixed)
        fwd = np.concatenate([np.asarray(J).reshape(robot.n, -1) for J in jf], axis=1)
        rev = np.concatenate([np.asarray(J).reshape(robot.n, -1) for J in jr], axis=1)
        # finite derivatives everywhere (the NaN trap of a naive norm at zero error)
        assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(rev))
        scale = np.abs(fwd).max()
        # forward and reverse mode are the same linear map: 1e-9 of the largest entry
        # (float64, different association orders only).
        fr = np.abs(fwd - rev).max() / scale
        msg = f"\n{scenario}: |τ|max {np.abs(y).max():.3g}, |dτ|max {scale:.3g}, fwd-rev {fr:.1e}"
        assert fr < 1e-9, msg

        def f_jvp(primals, tangents):
            return jnp.asarray(f(*primals)), jnp.asarray(contract(jf, tangents))

        def f_vjp(*primals):
            return jnp.asarray(f(*primals)), lambda ct: tuple(
                jnp.asarray(np.tensordot(np.asarray(ct), np.asarray(J), axes=1)) for J in jr
            )

        # central differences with eps = 1e-6 in float64: truncation ~eps²·|τ‴| and rounding
        # ~1e-16·|τ|/eps ≈ 1e-8 Nm; derivatives along the random directions are ~1e2..1e3 Nm,
        # so atol = rtol = 1e-5 leaves a wide margin over the observed error.
        check_jvp(f, f_jvp, args, atol=1e-5, rtol=1e-5, eps=1e-6)
        check_vjp(f, f_vjp, args, atol=1e-5, rtol=1e-5, eps=1e-6)
        # every column (each state and gain entry separately) against central differences
        h = 1e-6
        flat = np.concatenate([np.ravel(a) for a in args])
        sizes = [a.size for a in args]

        def unflat(x):
            out, k = [], 0
            for a, sz in zip(args, sizes, strict=True):
                out.append(x[k : k + sz].reshape(a.shape))
                k += sz
            return out

        fd = np.stack(
            [
                (np.asarray(f(*unflat(flat + h * e))) - np.asarray(f(*unflat(flat - h * e))))
                / (2 * h)
                for e in np.eye(flat.size)
            ],
            axis=1,
        )
        # per block: error relative to that block's largest derivative (floored at 1e-3 of the
        # overall largest: at zero error dτ/dK_task = −Jᵀx̃ is exactly 0); 1e-5 (FD as above;
        # observed ≤ 1e-8 at regular states and ~1e-6 near the singularity, where Λ ~ 1e6
        # makes the third derivatives large).
        k = 0
        for name, sz in zip(("q", "qd", "K_task", "xi_task", "K_null"), sizes, strict=True):
            blk = slice(k, k + sz)
            den = max(np.abs(fd[:, blk]).max(), 1e-3 * scale)
            err = np.abs(fwd[:, blk] - fd[:, blk]).max() / den
            msg += f", {name} {err:.1e}"
            assert err < 1e-5, msg
            k += sz
        print(msg)


# ---- 4. vmap, jit and retracing (float32) ------------------------------------------------------

BATCH_CFG = ControllerConfig()  # the defaults (dynamic projector, saturation on)
F32_TRACES = {"single": 0}
# These tests are about float32: they run with x64 off even where another module switched it
# on globally, so that nothing silently computes in float64.
x64_off = functools.partial(jax.enable_x64, False)


def float_leaves_not(tree, dtype) -> list[str]:
    return [
        jax.tree_util.keystr(path)
        for path, x in jax.tree_util.tree_leaves_with_path(tree)
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype
    ]


def test_float32_robot_loaded_under_x64():
    """A float32 Robot must be float32 throughout, also when loaded with x64 on (as every
    conftest.get_robot(id, "float64") call inside enable_x64 does for its float32 base robot).
    Regression: data_template came from mjx.make_data, which follows the x64 flag."""
    with jax.enable_x64(True):
        robot = nsi_jax.load_robot("panda")
        assert robot.dtype == jnp.float32
        assert not float_leaves_not(robot.mjx_model, jnp.float32)
        wrong = float_leaves_not(robot.data_template, jnp.float32)
        back = robot.astype("float64").astype("float32")  # Robot.astype under x64 as well
        wrong += float_leaves_not(back.data_template, jnp.float32)
    assert not wrong, f"float64 leaves in a float32 robot's data_template: {wrong[:4]}..."


def cheap_gains(robot, k=200.0):
    """Unit-mass damping: no eigendecomposition, the cheapest law for the large batch."""
    return Gains.diagonal(
        robot.n, translational=k, task_damping="unit_mass", null_damping="unit_mass"
    )


@functools.cache
def f32_fns():
    """Panda float32: single-state jit (counts its traces) and a batched jit(vmap), plus a fixed
    target from MuJoCo FK. Call under x64_off()."""
    robot = get_robot("panda")

    def one(q, qd, gains, target):
        return nsi_jax.torque(robot, nsi_jax.make_state(robot, q, qd), gains, target, BATCH_CFG)

    def single(q, qd, gains, target):
        F32_TRACES["single"] += 1  # Python side effect: runs once per trace
        return one(q, qd, gains, target)

    p, R = MjRef(robot, robot.q0, np.zeros(robot.n)).fk(robot.q0 + 0.1)
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    target = Target(
        f32(p), f32(R), f32(robot.q0), jnp.zeros(6, jnp.float32), jnp.zeros(6, jnp.float32)
    )
    return (
        robot,
        target,
        jax.jit(single, compiler_options=JIT_OPTS),
        jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)), compiler_options=JIT_OPTS),
    )


@functools.cache
def f32_batch():
    robot, target, _, batched = f32_fns()
    q, qd = random_states(robot, 4096, seed=31)
    q, qd = np.asarray(q, np.float32), np.asarray(qd, np.float32)
    tau = np.asarray(batched(q, qd, cheap_gains(robot), target))
    return q, qd, tau


def test_vmap_equals_loop_float32():
    with x64_off():
        robot, target, single, _ = f32_fns()
        q, qd, tau = f32_batch()
        gains = cheap_gains(robot)
        worst = 0.0
        for i in range(4):
            one = np.asarray(single(q[i], qd[i], gains, target))
            assert one.dtype == np.float32
            worst = max(worst, rel(tau[i], one))
            # float32 (eps 1.2e-7); batched and scalar code may fuse and sum in a different
            # order, and the law's solves amplify rounding by cond ≲ 1e3: 1e-4 of max(|τ|, 1).
            np.testing.assert_allclose(tau[i], one, rtol=0, atol=1e-4 * max(1.0, np.abs(one).max()))
        print(f"\nvmap vs loop float32: max rel {worst:.1e}")


def test_no_retrace_when_gains_change():
    with x64_off():
        robot, target, single, _ = f32_fns()
        q, qd = (np.asarray(a[0], np.float32) for a in random_states(robot, 1, seed=32))
        outs = [
            np.asarray(single(q, qd, cheap_gains(robot, k), target)) for k in (100.0, 200.0, 400.0)
        ]
        assert F32_TRACES["single"] == 1
        assert not np.allclose(outs[0], outs[2])  # the gains really are different inputs


def test_jit_batched_sizes():
    with x64_off():
        robot, target, _, batched = f32_fns()
        q, qd, tau = f32_batch()
        assert tau.shape == (4096, robot.n) and tau.dtype == np.float32
        assert np.all(np.isfinite(tau))
        lim = np.asarray(robot.torque_limits, np.float32)
        assert np.all(np.abs(tau) <= lim)  # saturation on by default
        t1 = np.asarray(batched(q[:1], qd[:1], cheap_gains(robot), target))
        assert t1.shape == (1, robot.n) and t1.dtype == np.float32
        # batch of one vs the same state in the batch of 4096 (float32, as above)
        np.testing.assert_allclose(
            t1[0], tau[0], rtol=0, atol=1e-4 * max(1.0, np.abs(tau[0]).max())
        )


# ---- 5. configuration errors ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"projector": "dynamical"}, "projector"),
        ({"basis": "svd"}, "basis"),
        ({"rotation_error": "euler"}, "rotation_error"),
        ({"torque_rate_limit_Nm_per_s": -1.0}, "torque_rate_limit_Nm_per_s"),
        ({"torque_rate_limit_Nm_per_s": float("nan")}, "torque_rate_limit_Nm_per_s"),
        ({"max_position_error_m": 0.0}, "max_position_error_m"),
        ({"projector_eps": -1e-3}, "projector_eps"),
        ({"damping_update_steps": 0}, "damping_update_steps"),
        ({"damping_update_steps": 2.5}, "damping_update_steps"),
        ({"damping_update_steps": True}, "damping_update_steps"),
    ],
)
def test_config_errors(kwargs, field):
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        ControllerConfig(**kwargs)


def test_held_damping_matrices():
    """Inertia-aware damping is recomputed at steps that are multiples of
    damping_update_steps and taken from the state otherwise; batched states with one unbatched
    step index work under vmap (the engine's case). Exact: the same function on the same
    inputs (held) or a copy of the state (1e-6 relative for the fresh case under vmap, float32
    batch-vs-single rounding)."""
    from nsi_jax.law.controller import damping_matrices, held_damping_matrices
    from nsi_jax.plant.dynamics import Terms

    with x64_off():
        robot = get_robot("panda")
        # synthetic terms (the damping design reads only M and J): no MJX compile needed
        rng = np.random.default_rng(5)
        n, b = robot.n, 3
        A = rng.standard_normal((b, n, n))
        M = np.einsum("bij,bkj->bik", A, A) / n + 0.2 * np.eye(n)
        z = np.zeros((b, n))
        t = Terms(
            q=z, qdot=z, M=M, J=rng.standard_normal((b, 6, n)), g=z, c=z,
            p_world_ee=np.zeros((b, 3)), R_world_ee=np.tile(np.eye(3), (b, 1, 1)),
            xdot_world_ee=np.zeros((b, 6)), Jdot=np.zeros((b, 6, n)),
            Jdot_qdot=np.zeros((b, 6)),
        )  # fmt: skip
        t = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), t)
        gains = Gains.default(robot)
        cfg = ControllerConfig(damping_update_steps=4)
        state = ControllerState.zeros(robot)._replace(
            D_task=jnp.full((6, 6), 7.0), D_null=jnp.full((robot.n, robot.n), 3.0)
        )
        held = jax.jit(
            jax.vmap(lambda t, s: held_damping_matrices(t, gains, cfg, state, s), in_axes=(0, None))
        )
        fresh = jax.jit(jax.vmap(lambda t: damping_matrices(t, gains, cfg)))(t)
        for step in (0, 4, 8):
            for a, b in zip(held(t, jnp.int32(step)), fresh, strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        for step in (1, 3, 6):
            D_task, D_null = held(t, jnp.int32(step))
            assert np.all(np.asarray(D_task) == 7.0) and np.all(np.asarray(D_null) == 3.0)
        # unit-mass damping on both sides: nothing to hold, always fresh
        um = dataclasses.replace(gains, task_damping="unit_mass", null_damping="unit_mass")
        b = jax.jit(lambda t: held_damping_matrices(t, um, cfg, state, jnp.int32(3)))(t)
        assert not np.any(np.asarray(b[0]) == 7.0)


def test_torque_rejects_rate_limit():
    cfg = ControllerConfig(torque_rate_limit_Nm_per_s=1000.0)
    with x64_off():
        robot, target, _, _ = f32_fns()
    # raised before any computation (the data is never read: the bare template suffices)
    with pytest.raises(ConfigError, match="torque_rate_limit_Nm_per_s"):
        nsi_jax.torque(robot, robot.data_template, Gains.default(robot), target, cfg)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"translational": -1.0}, "translational"),
        ({"translational": [200.0, float("inf"), 200.0]}, "translational"),
        ({"rotational": [10.0, float("nan"), 10.0]}, "rotational"),
        ({"rotational": [10.0, 10.0]}, "rotational"),
        ({"nullspace": -1.0}, "nullspace"),
        ({"nullspace": [10.0] * 3}, "nullspace"),
        ({"damping_ratio": 0.0}, "damping_ratio"),
        ({"null_damping_ratio": -0.5}, "null_damping_ratio"),
        ({"task_damping": "critical"}, "task_damping"),
    ],
)
def test_gains_diagonal_errors(kwargs, field):
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        Gains.diagonal(7, **kwargs)


def test_gains_validate():
    g = Gains.diagonal(7, nullspace=0.0)  # K_null = 0 is allowed (null space off)
    assert g.validate(7) is g
    K = np.diag([200.0, 200, 200, 10, 10, 10])
    bad_sym = K.copy()
    bad_sym[0, 3] = 5.0  # not symmetric
    indefinite = K.copy()
    indefinite[5, 5] = -1.0
    singular = K.copy()
    singular[5, 5] = 0.0  # PSD but not PD: K_task must be strictly positive definite
    for bad, what in (
        (bad_sym, "symmetric"),
        (indefinite, "positive definite"),
        (singular, "positive definite"),
    ):
        with pytest.raises(ConfigError, match=rf"^K_task: .*{what}"):
            dataclasses.replace(g, K_task=jnp.asarray(bad, jnp.float32)).validate(7)
    with pytest.raises(ConfigError, match=r"^K_task: expected a \(6, 6\)"):
        dataclasses.replace(g, K_task=jnp.eye(5)).validate(7)
    with pytest.raises(ConfigError, match=r"^D_null:"):
        dataclasses.replace(g, D_null=-jnp.ones(7)).validate(7)


# ---- 6. default gains ----------------------------------------------------------------------------


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_default_gains(robot_id):
    robot = get_robot(robot_id)
    g = Gains.default(robot)
    n = robot.n
    np.testing.assert_array_equal(g.K_task, np.diag([200.0] * 3 + [10.0] * 3))  # N/m, Nm/rad
    np.testing.assert_array_equal(g.K_null, 10.0 * np.eye(n))
    np.testing.assert_array_equal(g.D_task, np.ones(6))  # ratio ξ = 1 ...
    np.testing.assert_array_equal(g.D_null, np.ones(n))
    assert g.task_damping == g.null_damping == "inertia"  # ... w.r.t. the actual inertia
    assert g.K_task.dtype == robot.dtype == jnp.float32
    g.validate(n)
