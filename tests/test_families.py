"""The robot-side controllers' laws (nsi_jax.files.families) against independent numpy
implementations.

Each family's published equations are written out below in numpy, in the package's own terms
(its parameters, its quaternion / log-map error, its SVD-damped pseudo-inverse, its stage order),
on MuJoCo C terms (``mj_fullM``, ``mj_jacSite``, ``qfrc_bias``) and MuJoCo's C quaternion
routines — nothing from nsi_jax. Our law runs under ``family_config`` with the package
parameters mapped onto canonical Gains; one control step (with a previous torque, so the rate
clamp and output filter act) is compared at random states with random targets (nonzero
position and rotation error, nonzero velocities) on the Panda and the iiwa14, float64.

Compile budget: one jit(vmap) per robot evaluates every variant on the same MJX terms
(XLA optimization level 0, as in test_controller).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import get_robot, random_states

import nsi_jax
from nsi_jax import ConfigError, ControllerConfig, ControllerState, Gains, Target
from nsi_jax.files import families as fam
from nsi_jax.law.controller import law, rate_limit_step

JIT_OPTS = {"xla_backend_optimization_level": 0}
N_STATES = 20
ROBOTS = ("panda", "iiwa14")
# saturation off: the comparison is of the law, not of the actuator limits
BASE = ControllerConfig(saturate=False)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1.0))


# ---- MuJoCo C terms ------------------------------------------------------------------------------


class MjTerms:
    """M, J (linear rows first), g, c = C q̇, site pose and quaternion from MuJoCo's C API."""

    def __init__(self, robot: nsi_jax.Robot, q: np.ndarray, qd: np.ndarray):
        m = robot.mj_model
        self.q, self.qd = np.asarray(q, float), np.asarray(qd, float)
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        self.M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, self.M)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, robot.ee_site_id)
        self.J = np.vstack([jp, jr])
        s = robot.ee_site_id
        self.p = d.site_xpos[s].copy()
        self.R = d.site_xmat[s].reshape(3, 3).copy()
        bias = d.qfrc_bias.copy()
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self.g = d.qfrc_bias.copy()
        self.c = bias - self.g


def mat2quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(9))
    return q


def qmul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def qinv(a) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_negQuat(out, np.asarray(a, float))
    return out


def pinv_svd(A, lam) -> np.ndarray:
    """The packages' damped pseudo-inverse: ``V diag(σ / (σ² + λ²)) Uᵀ`` from a full SVD."""
    U, s, Vt = np.linalg.svd(A, full_matrices=True)
    S = np.zeros((A.shape[1], A.shape[0]))
    for i, si in enumerate(s):
        S[i, i] = si / (si * si + lam * lam)
    return Vt.T @ S @ U.T


def angle_axis(quat) -> np.ndarray:
    """axis·angle of a unit quaternion (w, x, y, z) as Eigen's AngleAxis builds it."""
    w, v = quat[0], quat[1:]
    n = np.linalg.norm(v)
    if n == 0.0:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(n, abs(w))
    return (-v if w < 0 else v) / n * angle


def log3(R) -> np.ndarray:
    """pinocchio's log3: rotation vector of R from its trace and skew part (0 < θ < π)."""
    theta = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return theta / (2.0 * np.sin(theta)) * w


def rate_clamp(tau, prev, delta):
    return prev + np.clip(tau - prev, -delta, delta)


# ---- the three laws in numpy (from the packages' equations) --------------------------------------


def np_franka_ros2(mj: MjTerms, tgt: dict, prm: dict, prev, delta_tau_max=None):
    """franka_ros2 Cartesian impedance example: returns τ_d (n,), the torque without gravity."""
    n = len(mj.q)
    orientation, orientation_d = mat2quat(mj.R), mat2quat(tgt["R"])
    if np.dot(orientation_d, orientation) < 0.0:
        orientation = -orientation
    err_q = qmul(qinv(orientation), orientation_d)
    error = np.concatenate([mj.p - tgt["p"], -mj.R @ err_q[1:]])
    kt, kr, kn = prm["translational_stiffness"], prm["rotational_stiffness"], prm["nullspace"]
    K = np.diag([kt] * 3 + [kr] * 3)
    D = np.diag([2 * np.sqrt(kt)] * 3 + [2 * np.sqrt(kr)] * 3)
    Jt_pinv = pinv_svd(mj.J.T, 0.2)
    tau_task = mj.J.T @ (-K @ error - D @ (mj.J @ mj.qd))
    tau_ns = (np.eye(n) - mj.J.T @ Jt_pinv) @ (
        kn * (tgt["q_null"] - mj.q) - 2.0 * np.sqrt(kn) * mj.qd
    )
    tau_d = tau_task + tau_ns + mj.c
    return tau_d if delta_tau_max is None else rate_clamp(tau_d, prev, delta_tau_max)


def np_crisp(mj: MjTerms, tgt: dict, prm: dict, prev, clamp=True):
    """crisp_controllers CartesianController (world-frame Jacobian, defaults of the yaml)."""
    n = len(mj.q)
    J = mj.J
    error = np.concatenate([tgt["p"] - mj.p, log3(tgt["R"] @ mj.R.T)])
    max_delta = np.array([0.1] * 3 + [0.5] * 3)  # task.error_clip defaults
    error = np.minimum(np.maximum(error, -max_delta), max_delta)
    k = np.array(prm["k"])  # k_pos_x.. k_rot_z
    d = np.array(prm["d"])
    K = np.diag(k)
    D = np.diag(np.where(d > 0, d, 2.0 * np.sqrt(k)))
    Kn = np.diag(prm["null_stiffness"] * np.array(prm["weights"]))
    if prm["null_damping"] > 0:
        Dn = np.diag(prm["null_damping"] * np.array(prm["weights"]))
    else:
        Dn = np.diag(2.0 * np.sqrt(np.diag(Kn)))
    kind = prm["projector_type"]
    if kind == "dynamic":
        Minv = np.linalg.inv(mj.M)
        Mx = pinv_svd(J @ Minv @ J.T, 0.01)  # operational_space_regularization
        J_bar = Minv @ J.T @ Mx
        P = np.eye(n) - J.T @ J_bar.T
    elif kind == "kinematic":
        P = np.eye(n) - pinv_svd(J, 1e-6) @ J  # nullspace.regularization
    else:
        P = np.eye(n)
    tau_task = J.T @ (K @ error - D @ (J @ mj.qd))
    tau_secondary = Kn @ (tgt["q_null"] - mj.q) + Dn @ (0.0 - mj.qd)
    tau_ns = np.clip(P @ tau_secondary, -5.0, 5.0)  # nullspace.max_tau
    tau_cor = mj.c if prm["coriolis"] else np.zeros(n)
    tau_d = tau_task + tau_ns + tau_cor  # use_gravity_compensation: false (the robot adds g)
    if not clamp:
        return tau_d
    tau_d = rate_clamp(tau_d, prev, 0.5)  # limit_torques, max_delta_tau
    return (1.0 - 0.5) * prev + 0.5 * tau_d  # EMA, filter.output_torque = 0.5


def np_cic(mj: MjTerms, tgt: dict, prm: dict, prev, clamp=True):
    """M. Mayr's CartesianImpedanceController::calculateCommandedTorques (world control frame)."""
    n = len(mj.q)
    orientation, orientation_d = mat2quat(mj.R), mat2quat(tgt["R"])
    if np.dot(orientation_d, orientation) < 0.0:
        orientation = -orientation
    error = np.concatenate([mj.p - tgt["p"], angle_axis(qmul(orientation, qinv(orientation_d)))])
    k = np.array(prm["k"])
    f = np.array(prm["factors"])
    K = np.diag(k)
    D = np.diag(f * 2.0 * np.sqrt(k))
    kn = prm["null_stiffness"]
    dn = prm["null_factor"] * 2.0 * np.sqrt(kn)
    Jt_pinv = pinv_svd(mj.J.T, 0.2)
    tau_task = mj.J.T @ (-K @ error - D @ (mj.J @ mj.qd))
    tau_ns = (np.eye(n) - mj.J.T @ Jt_pinv) @ (kn * (tgt["q_null"] - mj.q) - dn * mj.qd)
    tau_d = tau_task + tau_ns
    return rate_clamp(tau_d, prev, 1.0) if clamp else tau_d  # delta_tau_max


# ---- package parameters → canonical Gains (the documented mapping) -------------------------------


def gains_franka(n, prm) -> Gains:
    return Gains.diagonal(
        n,
        prm["translational_stiffness"],
        prm["rotational_stiffness"],
        prm["nullspace"],
        1.0,
        1.0,
        "unit_mass",
        "unit_mass",
        dtype=jnp.float64,
    )


def gains_crisp(n, prm) -> Gains:
    k, d = np.array(prm["k"]), np.array(prm["d"])
    kn = prm["null_stiffness"] * np.array(prm["weights"])
    D_task = np.diag(np.where(d > 0, d, 2.0 * np.sqrt(k)))  # absolute per axis
    if prm["null_damping"] > 0:
        D_null, null_mode = np.diag(prm["null_damping"] * np.array(prm["weights"])), "absolute"
    else:
        D_null, null_mode = np.ones(n), "unit_mass"
    a = functools.partial(jnp.asarray, dtype=jnp.float64)
    return Gains(a(np.diag(k)), a(D_task), a(np.diag(kn)), a(D_null), "absolute", null_mode)


def gains_cic(n, prm) -> Gains:
    return Gains.diagonal(
        n,
        prm["k"][:3],
        prm["k"][3:],
        prm["null_stiffness"],
        prm["factors"],
        prm["null_factor"],
        "unit_mass",
        "unit_mass",
        dtype=jnp.float64,
    )


def random_params(rng, n) -> dict[str, dict]:
    """Random package parameters for each variant (inside the packages' parameter bounds)."""
    kt = lambda: float(rng.uniform(100.0, 1000.0))  # noqa: E731
    kr = lambda: float(rng.uniform(5.0, 50.0))  # noqa: E731
    franka = {"translational_stiffness": kt(), "rotational_stiffness": kr(), "nullspace": 8.0}
    k6 = [kt(), kt(), kt(), kr(), kr(), kr()]
    # crisp: explicit damping on some axes, 2√K (d = −1) on the others
    d6 = [40.0, -1.0, 25.0, -1.0, 3.0, -1.0]
    crisp_k = {
        "k": k6,
        "d": d6,
        "null_stiffness": 6.0,
        "weights": list(rng.uniform(0.5, 2.0, n)),
        "null_damping": 1.5,
        "projector_type": "kinematic",
        "coriolis": False,
    }
    crisp_d = {**crisp_k, "null_damping": -1.0, "projector_type": "dynamic", "coriolis": True}
    crisp_n = {**crisp_k, "projector_type": "none"}
    cic = {
        "k": [kt(), kt(), kt(), kr(), kr(), kr()],
        "factors": list(rng.uniform(0.3, 1.0, 6)),
        "null_stiffness": 9.0,
        "null_factor": 0.7,
    }
    return {
        "franka_ros2": franka,
        "franka_ros1_clamp": franka,
        "crisp_kinematic": crisp_k,
        "crisp_dynamic": crisp_d,
        "crisp_none": crisp_n,
        "cic": cic,
    }


# variant → (family, options, numpy law, gains mapping)
VARIANTS = {
    "franka_ros2": ("franka_ros2", {}, np_franka_ros2, gains_franka),
    "franka_ros1_clamp": ("franka_ros2", {"max_delta_tau_Nm": 1.0}, None, gains_franka),
    "crisp_kinematic": ("crisp", {}, np_crisp, gains_crisp),
    "crisp_dynamic": (
        "crisp",
        {"nullspace_projector": "dynamic", "coriolis_compensation": True},
        np_crisp,
        gains_crisp,
    ),
    "crisp_none": ("crisp", {"nullspace_projector": "none"}, np_crisp, gains_crisp),
    "cic": ("cartesian_impedance_controller", {}, np_cic, gains_cic),
}


def np_variant(name, mj, tgt, prm, prev, clamp=True):
    if name == "franka_ros2":
        return np_franka_ros2(mj, tgt, prm, prev)
    if name == "franka_ros1_clamp":
        return np_franka_ros2(mj, tgt, prm, prev, 1.0 if clamp else None)
    return VARIANTS[name][2](mj, tgt, prm, prev, clamp)


def make_targets(robot, q, rng) -> dict[str, np.ndarray]:
    """Target pose = FK at q + N(0, 0.3) per joint (position errors ~0.1-0.3 m, rotation errors
    ~0.2-1 rad), random null posture; regulation (ẋ_d = 0: none of the packages has one)."""
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    ps, Rs = [], []
    for qi in q:
        d.qpos[:] = qi + rng.normal(0.0, 0.3, robot.n)
        mujoco.mj_forward(m, d)
        ps.append(d.site_xpos[robot.ee_site_id].copy())
        Rs.append(d.site_xmat[robot.ee_site_id].reshape(3, 3).copy())
    return {
        "p": np.array(ps),
        "R": np.array(Rs),
        "q_null": q + rng.normal(0.0, 0.3, q.shape),
    }


@functools.cache
def evaluate_fn(robot_id: str):
    """jit(vmap) of one control step of every variant on the same MJX terms (float64)."""
    robot = get_robot(robot_id, "float64")
    cfgs = {k: fam.family_config(f, o, BASE) for k, (f, o, _, _) in VARIANTS.items()}

    def one(q, qd, target, tau_prev, gains):
        d = nsi_jax.make_state(robot, q, qd)
        t = nsi_jax.terms(robot, d, with_jdot=False)
        out = {}
        for name, cfg in cfgs.items():
            state = ControllerState.zeros(robot)._replace(tau_cmd=tau_prev[name])
            tau, s = law(t, gains[name], target, cfg, robot.torque_limits, state, dt=robot.dt)
            out[name] = (tau, s.tau_cmd)
        return out

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None)), compiler_options=JIT_OPTS)


@functools.cache
def evaluate(robot_id: str):
    with jax.enable_x64(True):
        robot = get_robot(robot_id, "float64")
        q, qd = random_states(robot, N_STATES, seed=21)
        rng = np.random.default_rng(22)
        tgts = make_targets(robot, q, rng)
        params = random_params(rng, robot.n)
        gains = {k: VARIANTS[k][3](robot.n, params[k]) for k in VARIANTS}
        mjs = [MjTerms(robot, q[i], qd[i]) for i in range(N_STATES)]
        tgt_i = [{k: v[i] for k, v in tgts.items()} for i in range(N_STATES)]
        zeros = np.zeros(robot.n)
        # previous commanded torque: this step's unclamped torque ± up to 1.5 Nm, so that the
        # per-step clamps (0.5 / 1.0 Nm) act on some joints and not on others
        prev = {
            k: np.array(
                [
                    np_variant(k, mjs[i], tgt_i[i], params[k], zeros, clamp=False)
                    + rng.uniform(-1.5, 1.5, robot.n)
                    for i in range(N_STATES)
                ]
            )
            for k in VARIANTS
        }
        ref = {
            k: np.array(
                [np_variant(k, mjs[i], tgt_i[i], params[k], prev[k][i]) for i in range(N_STATES)]
            )
            for k in VARIANTS
        }
        g = np.array([mj.g for mj in mjs])
        a = functools.partial(jnp.asarray, dtype=jnp.float64)
        z6 = a(np.zeros((N_STATES, 6)))
        target = Target(a(tgts["p"]), a(tgts["R"]), a(tgts["q_null"]), z6, z6)
        out = evaluate_fn(robot_id)(q, qd, target, {k: a(v) for k, v in prev.items()}, gains)
        out = jax.tree.map(np.asarray, out)
        return {"ref": ref, "prev": prev, "g": g, "out": out, "mjs": mjs, "tgts": tgt_i}


@pytest.mark.parametrize("robot_id", ROBOTS)
def test_family_laws_match_numpy(robot_id):
    ev = evaluate(robot_id)
    worst = {}
    for name in VARIANTS:
        tau, tau_cmd = ev["out"][name]
        ref = ev["ref"][name]
        # commanded torque (without gravity): the package's τ_d; and the total τ = τ_d + g
        # (the robot adds g; here the gravity stage of our law, g from MJX vs MuJoCo C)
        worst[name] = max(
            max(rel(tau_cmd[i], ref[i]) for i in range(N_STATES)),
            max(rel(tau[i], ref[i] + ev["g"][i]) for i in range(N_STATES)),
        )
    print(f"\n{robot_id}: max relative error per family variant over {N_STATES} states:", worst)
    # 1e-8 relative (float64): MJX vs MuJoCo C terms agree to ~1e-13, and the damped projectors
    # are solves (Cholesky of J Jᵀ + λ² I; complex-symmetric LLᵀ of A − iλI, cond ~ cond(A) ≲
    # 1e6) where the reference uses an SVD; observed values are printed above.
    for name, err in worst.items():
        assert err < 1e-8, (name, err)


@pytest.mark.parametrize("robot_id", ROBOTS)
def test_family_stages_act(robot_id):
    """The comparison above is not vacuous: the rate clamps act on some joints and not on all,
    crisp's error clip and null-space clip act, and the damped projector leaks into the task
    (franka's law differs from the same law with the exact kinematic projector)."""
    ev = evaluate(robot_id)
    for name, delta in (("franka_ros1_clamp", 1.0), ("crisp_kinematic", 0.5), ("cic", 1.0)):
        prev, ref = ev["prev"][name], ev["ref"][name]
        step = np.abs(ref - prev)
        if name.startswith("crisp"):
            step = step / 0.5  # after the EMA with α = 0.5
        clamped = np.isclose(step, delta, rtol=0, atol=1e-12)
        assert 0.1 < clamped.mean() < 0.9, (name, clamped.mean())
    # crisp's per-axis error clip (0.1 m, 0.5 rad) is active at some states
    errs = np.array(
        [
            np.concatenate([t["p"] - mj.p, log3(t["R"] @ mj.R.T)])
            for mj, t in zip(ev["mjs"], ev["tgts"], strict=True)
        ]
    )
    assert np.any(np.abs(errs[:, :3]) > 0.1) and np.any(np.abs(errs[:, 3:]) > 0.5)
    assert np.any(np.abs(errs[:, :3]) < 0.1)
    # the damped projector (λ = 0.2) is not the exact one: at every state it changes the
    # projected null-space torque by more than 1e-6 relative (so 1e-8 agreement pins λ)
    for mj in ev["mjs"]:
        n = len(mj.q)
        tau0 = np.random.default_rng(0).normal(size=n)
        P_damped = np.eye(n) - mj.J.T @ pinv_svd(mj.J.T, 0.2)
        P_exact = np.eye(n) - mj.J.T @ pinv_svd(mj.J.T, 0.0)
        assert rel(P_damped @ tau0, P_exact @ tau0) > 1e-6


# ---- defaults, options, gains -------------------------------------------------------------------


def test_default_config_unchanged():
    """The new options default to off, so ControllerConfig() runs today's law (the existing
    tests of test_controller check it against its numpy law); the robot's rate-limit step is
    exactly rate·dt."""
    c = ControllerConfig()
    assert c.pinv_damping is None and c.coriolis_compensation is False
    assert c.max_delta_tau_Nm is None and c.error_clip == "norm"
    assert c.null_torque_limit_Nm is None and c.torque_filter is None and not c.needs_state
    assert rate_limit_step(ControllerConfig(torque_rate_limit_Nm_per_s=1000.0), 1e-3) == 1.0
    assert rate_limit_step(c, 1e-3) is None
    # the controller's own clamp is not the robot's limiter
    assert rate_limit_step(ControllerConfig(max_delta_tau_Nm=0.5), 1e-3) is None


def test_family_config_fields():
    f = fam.family_config("franka_ros2")
    assert (f.projector, f.pinv_damping, f.rotation_error) == ("kinematic", 0.2, "quaternion")
    assert f.coriolis_compensation and f.max_delta_tau_Nm is None and f.gravity_compensation
    c = fam.family_config("crisp", {"nullspace_projector": "dynamic"})
    assert (c.projector, c.pinv_damping, c.error_clip) == ("dynamic", 0.01, "per_axis")
    assert (c.max_position_error_m, c.max_rotation_error_rad) == (0.1, 0.5)
    assert (c.max_delta_tau_Nm, c.null_torque_limit_Nm, c.torque_filter) == (0.5, 5.0, 0.5)
    assert fam.family_config("crisp").pinv_damping == 1e-6
    m = fam.family_config("cartesian_impedance_controller", {"max_delta_tau_Nm": None})
    assert m.max_delta_tau_Nm is None and not m.coriolis_compensation and m.pinv_damping == 0.2
    # base fields are kept, feedforward is dropped
    b = fam.family_config("crisp", base=ControllerConfig(control_dt_s=2e-3, feedforward=True))
    assert b.control_dt_s == 2e-3 and not b.feedforward


@pytest.mark.parametrize(
    ("family", "options", "field"),
    [
        ("franka", {}, "family"),
        ("crisp", {"max_tau": 5.0}, "max_tau"),
        ("crisp", {"nullspace_projector": "khatib"}, "nullspace_projector"),
        ("franka_ros2", {"nullspace_projector": "dynamic"}, "nullspace_projector"),
        ("franka_ros2", {"max_position_error_m": 0.1}, "max_position_error_m"),
        ("cartesian_impedance_controller", {"coriolis_compensation": True}, "coriolis_"),
        ("crisp", {"max_delta_tau_Nm": -1.0}, "max_delta_tau_Nm"),
        ("crisp", {"pinv_damping": float("nan")}, "pinv_damping"),
        ("crisp", {"pinv_damping": "0.2"}, "pinv_damping"),
        ("crisp", {"output_torque_filter": 1.5}, "output_torque_filter"),
        ("crisp", {"coriolis_compensation": "yes"}, "coriolis_compensation"),
    ],
)
def test_family_config_errors(family, options, field):
    with pytest.raises(ConfigError, match=rf"^{field}"):
        fam.family_config(family, options)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"pinv_damping": -0.1}, "pinv_damping"),
        ({"max_delta_tau_Nm": 0.0}, "max_delta_tau_Nm"),
        ({"error_clip": "box"}, "error_clip"),
        ({"null_torque_limit_Nm": float("inf")}, "null_torque_limit_Nm"),
        ({"torque_filter": 0.0}, "torque_filter"),
        ({"coriolis_compensation": 1}, "coriolis_compensation"),
    ],
)
def test_new_config_errors(kwargs, field):
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        ControllerConfig(**kwargs)


def test_stateless_torque_rejects_stateful_options():
    panda = get_robot("panda")
    cfg = fam.family_config("cartesian_impedance_controller")  # delta_tau_max 1 Nm
    z = jnp.zeros(3)
    target = Target(z, jnp.eye(3), jnp.zeros(panda.n), jnp.zeros(6), jnp.zeros(6))
    # raised before any computation (the bare data template is never read)
    with pytest.raises(ConfigError, match="max_delta_tau_Nm"):
        nsi_jax.torque(panda, panda.data_template, Gains.default(panda), target, cfg)


@pytest.mark.parametrize("family", fam.FAMILIES)
def test_default_gains_representable(family):
    panda = get_robot("panda")
    gains, options = fam.family_default_gains(family, panda)
    assert fam.family_gains_check(family, gains) == []
    gains.validate(panda.n)
    assert options == fam.resolve_options(family)
    fam.family_config(family, options)  # the resolved options are accepted back


def test_gains_check_messages():
    n = 7
    um = dict(task_damping="unit_mass", null_damping="unit_mass", dtype=jnp.float64)
    with jax.enable_x64(True):
        per_axis = Gains.diagonal(n, [300.0, 400.0, 500.0], 20.0, 10.0, 1.0, 1.0, **um)
        factors = Gains.diagonal(n, 300.0, 20.0, 10.0, 0.7, 1.0, **um)
        inertia = Gains.diagonal(n, dtype=jnp.float64)
        full = dataclasses.replace(
            per_axis, K_task=per_axis.K_task.at[0, 1].set(5.0).at[1, 0].set(5.0)
        )
        joint_k = Gains.diagonal(n, 300.0, 20.0, np.linspace(1.0, 7.0, n), 1.0, 1.0, **um)
    franka = fam.family_gains_check("franka_ros2", per_axis)
    assert franka == ["task stiffness not scalar (one translational, one rotational value)"]
    assert any("task damping not 2√K" in s for s in fam.family_gains_check("franka_ros2", factors))
    assert fam.family_gains_check("cartesian_impedance_controller", per_axis) == []
    assert fam.family_gains_check("cartesian_impedance_controller", factors) == []
    assert fam.family_gains_check("crisp", per_axis) == []
    assert any("inertia-aware" in s for s in fam.family_gains_check("crisp", inertia))
    assert any("not diagonal" in s for s in fam.family_gains_check("crisp", full))
    assert fam.family_gains_check("crisp", joint_k) == []  # per-joint weights
    assert any(
        "null-space stiffness not scalar" in s
        for s in fam.family_gains_check("cartesian_impedance_controller", joint_k)
    )
    # crisp's explicit null-space damping: damping · weights, proportional to K_n
    with jax.enable_x64(True):
        prop = dataclasses.replace(joint_k, D_null=0.5 * joint_k.K_null, null_damping="absolute")
        other = dataclasses.replace(prop, D_null=prop.D_null.at[0, 0].set(9.0))
    assert fam.family_gains_check("crisp", prop) == []
    assert any("proportional" in s for s in fam.family_gains_check("crisp", other))


# ---- tuning within a family (tuning.params, nsi-jax tune --family) -----------------------------


@pytest.mark.parametrize(
    ("family", "count"),
    [("franka_ros2", 3), ("crisp", 14), ("cartesian_impedance_controller", 14)],
)
def test_family_parameterization(family, count):
    """θ holds exactly the family's numbers; every θ maps to gains the family represents
    exactly (family_gains_check empty), the defaults round-trip, gradients reach every entry."""
    from tuning.params import Parameterization

    with jax.enable_x64(True):
        robot = get_robot("panda", "float64")
        p = Parameterization.for_robot(robot, family=family)
        assert p.num_params() == count
        g0, _ = fam.family_default_gains(family, robot)
        theta = p.init_theta(g0)
        g = p.to_gains(theta)
        # defaults strictly inside the bounds round-trip to rounding; cic's factor 1 sits on its
        # bound [0, 1] and is moved inside by INIT_MARGIN of the log range (ratio > 0.998)
        np.testing.assert_allclose(np.asarray(g.K_task), np.asarray(g0.K_task), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(g.D_task), np.asarray(g0.D_task), rtol=2e-3)
        rng = np.random.default_rng(5)
        for _ in range(5):
            vec = jnp.asarray(rng.normal(0.0, 3.0, count))
            gr = p.to_gains(p.unflatten(vec, theta))
            assert fam.family_gains_check(family, gr) == [], family
            if family == "cartesian_impedance_controller":
                assert np.all(np.asarray(gr.D_task) <= 1.0)

        def total(v):
            gg = p.to_gains(p.unflatten(v, theta))
            return jnp.sum(gg.K_task) + jnp.sum(gg.K_null) + jnp.sum(gg.D_task) + jnp.sum(gg.D_null)

        grad = np.asarray(jax.grad(total)(p.flatten(theta)))
        assert np.all(np.isfinite(grad)) and np.all(grad != 0.0)


def test_family_parameterization_errors():
    from tuning.params import Parameterization

    panda = get_robot("panda")
    with pytest.raises(ConfigError, match="^family:"):
        Parameterization.for_robot(panda, family="franka")
    with pytest.raises(ConfigError, match="^kind:"):
        Parameterization.for_robot(panda, kind="full", family="crisp")
    with pytest.raises(ConfigError, match="^task_damping:"):
        Parameterization(n=7, family="crisp")  # inertia-aware damping: not a family's
    with pytest.raises(ConfigError, match="^damping_ratio:"):
        Parameterization(
            n=7, family="cartesian_impedance_controller", task_damping="unit_mass",
            null_damping="unit_mass", damping_ratio=(0.3, 2.0),
        )  # fmt: skip
    # gains a family cannot hold: projected (clip) or refused
    p = Parameterization.for_robot(panda, family="franka_ros2")
    per_axis = Gains.diagonal(7, [300.0, 400.0, 500.0], 20.0, 10.0, 1.0, 1.0, "unit_mass",
                              "unit_mass")  # fmt: skip
    with pytest.raises(ConfigError, match="^gains: family 'franka_ros2' cannot hold"):
        p.init_theta(per_axis, clip=False)
    g = p.to_gains(p.init_theta(per_axis))
    assert np.allclose(np.diag(np.asarray(g.K_task))[:3], 400.0, rtol=1e-5)


def test_tune_family_names_match():
    from tuning.commands import tune

    assert tune.FAMILIES == fam.FAMILIES


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--family", "franka"], "--for"),
        (["--for", "franka"], "--for"),
        (["--family", "crisp", "--param", "full"], "--param"),
        (["--family", "crisp", "--family-options", "{foo: 1}"], "--family-options: foo"),
        (["--family-options", "{nullspace_projector: dynamic}"], "--family-options"),
        (["--family", "crisp", "--family-options", "[1, 2]"], "--family-options"),
        (
            ["--family", "franka_ros2", "--family-options", "{nullspace_projector: dynamic}"],
            "--family-options: nullspace_projector",
        ),
    ],
)
def test_tune_family_bad_input(tmp_path, capsys, extra, field):
    from tuning.cli import main

    out = tmp_path / "out"
    code = main(["tune", "--out", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and field in err, err
    assert not out.exists()


def test_damped_projectors_finite_gradients_at_singular_J():
    """λ > 0: value and gradient of the damped projections stay finite where J loses rank
    (two equal columns and a zero row) — the reason the packages damp; the SVD form equals the
    solve form there too (kinematic 1e-10: cond(J Jᵀ + λ² I) ≤ |J|²/λ² ~ 1e3 at λ = 0.2, ~1e6 at
    0.01; dynamic 1e-8: cond(A − iλ I) ≤ |A|/λ, with explicit inverses on the numpy side)."""
    from nsi_jax.law import damped_pinv as dp

    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        J = rng.normal(size=(6, 7))
        J[:, 1] = J[:, 0]
        J[5, :] = 0.0
        A = rng.normal(size=(7, 7))
        M = A @ A.T + 7.0 * np.eye(7)
        v = rng.normal(size=7)

        @functools.partial(jax.jit, compiler_options=JIT_OPTS)
        def evaluate(J, M, v, lam):
            def sq(f):
                return lambda J, M: jnp.sum(f(J, M) ** 2)

            kin = sq(lambda J, M: dp.project_kinematic_damped(J, v, lam))
            dyn = sq(lambda J, M: dp.project_dynamic_damped(J, M, v, lam))
            return {
                "P_kin": dp.projector_kinematic_damped(J, lam),
                "Pv_kin": dp.project_kinematic_damped(J, v, lam),
                "P_dyn": dp.projector_dynamic_damped(J, M, lam),
                "Pv_dyn": dp.project_dynamic_damped(J, M, v, lam),
                "grads": (jax.grad(kin, (0, 1))(J, M), jax.grad(dyn, (0, 1))(J, M)),
            }

        for lam in (0.2, 0.01):
            out = jax.tree.map(np.asarray, evaluate(J, M, v, lam))
            P_kin = np.eye(7) - J.T @ pinv_svd(J.T, lam)
            Minv = np.linalg.inv(M)
            P_dyn = np.eye(7) - J.T @ pinv_svd(J @ Minv @ J.T, lam) @ J @ Minv
            assert rel(out["P_kin"], P_kin) < 1e-10 and rel(out["Pv_kin"], P_kin @ v) < 1e-10
            assert rel(out["P_dyn"], P_dyn) < 1e-8 and rel(out["Pv_dyn"], P_dyn @ v) < 1e-8
            assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(out["grads"]))


def test_damped_dynamic_projection_float32():
    """crisp's dynamic projector in float32 at random Panda postures (cond(A) up to ~1e6): the
    complex-shift solve keeps it within 2e-5 of float64 (observed ~5e-6; a solve with
    A² + λ² I, cond(A)², was off by up to 1e-2)."""
    from nsi_jax.law import damped_pinv as dp

    robot = get_robot("panda")
    q, qd = random_states(robot, 30, seed=4)
    mjs = [MjTerms(robot, q[i], qd[i]) for i in range(len(q))]
    J = np.array([m.J for m in mjs])
    M = np.array([m.M for m in mjs])
    v = np.random.default_rng(6).normal(size=(len(q), robot.n))
    fn = jax.jit(
        jax.vmap(lambda J, M, v: dp.project_dynamic_damped(J, M, v, 0.01)),
        compiler_options=JIT_OPTS,
    )
    with jax.enable_x64(True):
        ref = np.asarray(fn(J, M, v))
    with jax.enable_x64(False):
        got = np.asarray(fn(*(jnp.asarray(x, jnp.float32) for x in (J, M, v))))
    assert got.dtype == np.float32
    worst = max(rel(got[i], ref[i]) for i in range(len(q)))
    print(f"\nfloat32 vs float64, crisp dynamic projector: {worst:.2g}")
    assert worst < 2e-5, worst
