"""MJX terms (M, J, g, c, J̇q̇) against MuJoCo C, on every robot and both fixtures.

Tolerances: float64 1e-9 relative (both sides are the same recursive algorithms in double
precision; observed errors are ~1e-15, so 1e-9 leaves room for other summation orders). float32
1e-4 relative (float32 epsilon is 1.2e-7; 7-link recursions amplify rounding by 10-100x).
Relative means max|a - b| / max|b| per state and quantity.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import ROBOT_IDS, get_robot, random_states

import nsi_jax

N_STATES = 50


def reference_terms(robot: nsi_jax.Robot, q: np.ndarray, qd: np.ndarray) -> dict[str, np.ndarray]:
    """M, J, g, c from MuJoCo's C API (float64)."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, robot.ee_site_id)
    bias = d.qfrc_bias.copy()
    p, R = d.site_xpos[robot.ee_site_id].copy(), d.site_xmat[robot.ee_site_id].reshape(3, 3).copy()
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    g = d.qfrc_bias.copy()
    return {"M": M, "J": np.vstack([jacp, jacr]), "g": g, "c": bias - g, "p": p, "R": R}


@functools.cache
def batched_terms(robot: nsi_jax.Robot, with_jdot: bool = False):
    def one(q, qd):
        return nsi_jax.terms(robot, nsi_jax.make_state(robot, q, qd), with_jdot=with_jdot)

    return jax.jit(jax.vmap(one))


def rel_err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - b)) / max(np.max(np.abs(b)), 1e-12))


@functools.cache
def references(robot_id: str):
    robot = get_robot(robot_id)
    q, qd = random_states(robot, N_STATES, seed=1)
    refs = [reference_terms(robot, q[i], qd[i]) for i in range(N_STATES)]
    return q, qd, refs


def _check(robot_id, dtype_name, tol):
    robot = get_robot(robot_id, dtype_name)
    q, qd, refs = references(robot_id)
    out = batched_terms(robot)(jnp.asarray(q, robot.dtype), jnp.asarray(qd, robot.dtype))
    assert out.M.dtype == jnp.dtype(dtype_name)
    worst = {}
    for i, ref in enumerate(refs):
        for name, got in (("M", out.M), ("J", out.J), ("g", out.g), ("c", out.c)):
            worst[name] = max(worst.get(name, 0.0), rel_err(got[i], ref[name]))
        worst["p"] = max(worst.get("p", 0.0), rel_err(out.p_world_ee[i], ref["p"]))
        worst["R"] = max(worst.get("R", 0.0), rel_err(out.R_world_ee[i], ref["R"]))
        np.testing.assert_allclose(out.xdot_world_ee[i], ref["J"] @ qd[i], atol=tol * 10)
    assert all(v < tol for v in worst.values()), worst


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_terms_match_mujoco_float64(robot_id):
    with jax.enable_x64(True):
        _check(robot_id, "float64", 1e-9)


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_terms_match_mujoco_float32(robot_id):
    _check(robot_id, "float32", 1e-4)


@pytest.mark.parametrize("robot_id", ["panda", "panda_rail"])
def test_jdot_qdot_matches_central_difference(robot_id):
    """J̇q̇ from jax.jvp vs (J(q + h q̇) - J(q - h q̇)) / 2h · q̇, float64, h = 1e-6.

    Panda (hinges) and panda_rail (a slide joint, r = 2): iiwa14 and arm6 run the same
    hinge-chain code (dropped to keep the suite's compile time down).

    Truncation error is O(h²) ≈ 1e-12 and rounding ≈ eps/h ≈ 1e-10, so 1e-7 relative is loose.
    """
    with jax.enable_x64(True):
        robot = get_robot(robot_id, "float64")
        q, qd = random_states(robot, 8, seed=2)
        f = batched_terms(robot, with_jdot=True)
        h = 1e-6
        jd = f(q, qd).Jdot_qdot
        Jp, Jm = f(q + h * qd, qd).J, f(q - h * qd, qd).J
        fd = np.einsum("bij,bj->bi", (np.asarray(Jp) - np.asarray(Jm)) / (2 * h), qd)
        for i in range(len(q)):
            assert rel_err(jd[i], fd[i]) < 1e-7


def test_vmap_equals_loop(panda):
    # without J̇ (its jvp through the kinematics doubles the compile; J̇ is checked per state
    # against central differences above, and vmap of a jvp is plain JAX)
    q, qd = random_states(panda, 6, seed=3)
    one = jax.jit(
        lambda q, qd: nsi_jax.terms(panda, nsi_jax.make_state(panda, q, qd), with_jdot=False)
    )
    batched = batched_terms(panda, with_jdot=False)(q, qd)
    for i in range(len(q)):
        single = one(q[i], qd[i])
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            # float32; vectorized and scalar code may sum in a different order: 1e-5 relative.
            np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-5 * max(1.0, np.abs(a).max()))


def test_jitted_terms_do_not_retrace(panda):
    traces = []

    @jax.jit
    def f(q, qd):
        traces.append(1)
        return nsi_jax.terms(panda, nsi_jax.make_state(panda, q, qd), with_jdot=False).M

    q, qd = random_states(panda, 4, seed=4)
    for i in range(4):
        f(jnp.asarray(q[i], jnp.float32), jnp.asarray(qd[i], jnp.float32)).block_until_ready()
    assert len(traces) == 1


def test_gravity_sees_payload_mass(panda):
    """g from the traced model: adding 1 kg to the last link changes g like MuJoCo C does."""
    mj = panda.mj_model
    body = panda.ee_body_id
    mass = panda.mjx_model.body_mass.at[body].add(1.0)
    model = panda.mjx_model.replace(body_mass=mass)
    q = panda.q0
    d = nsi_jax.make_state(panda, q, np.zeros(panda.n), model=model)
    g = nsi_jax.terms(panda, d, model=model, with_jdot=False).g
    mj2 = mujoco.MjModel.from_xml_path(str(panda.path))
    mj2.body_mass[body] += 1.0
    dd = mujoco.MjData(mj2)
    dd.qpos[:] = q
    mujoco.mj_forward(mj2, dd)
    assert mj.body_mass[body] + 1.0 == pytest.approx(mj2.body_mass[body])
    assert rel_err(g, dd.qfrc_bias) < 1e-4
