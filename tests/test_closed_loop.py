"""Closed loop in MJX at 1 kHz on the Panda: stiffness, decoupling, convergence, feedforward.

All tests share compiled rollouts of one shape (batch BATCH, STEPS control steps), one per
controller configuration (dynamic, kinematic, dynamic + feedforward), to keep compile time low.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nsi_jax
from nsi_jax.law import nullspace
from nsi_jax.plant import physics
from nsi_jax.plant.target import Target
from nsi_jax.simulation import sim

BATCH = 8
STEPS = 3000  # 3 s at 1 kHz
DT = 1e-3
CIRCLE_HZ = 0.5


def _target_fn(p0, R_d, q_null, radius):
    """Circle of ``radius`` [m] in the world xy plane at CIRCLE_HZ starting at p0 (radius 0:
    hold p0). Analytic ẋ_d and ẍ_d for the feedforward."""
    w = 2 * np.pi * CIRCLE_HZ

    def fn(k):
        t = k * DT
        c, s = jnp.cos(w * t), jnp.sin(w * t)
        p = p0 + radius * jnp.array([c - 1.0, s, 0.0])
        v = radius * w * jnp.array([-s, c, 0.0])
        a = -radius * w * w * jnp.array([c, s, 0.0])
        z3 = jnp.zeros(3)
        return Target(p, R_d, q_null, jnp.concatenate([v, z3]), jnp.concatenate([a, z3]))

    return fn


@functools.cache
def batched_rollout(config: nsi_jax.ControllerConfig):
    robot = nsi_jax.load_robot("panda")
    gains = nsi_jax.Gains.default(robot)

    def one(q_init, q_null, p0, R_d, radius, wrench):
        target_fn = _target_fn(p0, R_d, q_null, radius)

        def xfrc_fn(k, d):
            return physics.ee_wrench_to_xfrc(robot, d, wrench)

        _, rec = sim.rollout(robot, gains, q_init, STEPS, target_fn, xfrc_fn, config)
        return rec

    return robot, jax.jit(jax.vmap(one))


def _run(config, q_init, q_null, p0, R_d, radius, wrench):
    """Pad the episode batch to BATCH (one compiled shape) and cut the padding off again."""
    _, f = batched_rollout(config)
    n = q_init.shape[0]
    assert n <= BATCH

    def pad(x):
        x = jnp.asarray(x, jnp.float32)
        return jnp.concatenate([x, jnp.repeat(x[:1], BATCH - n, axis=0)], axis=0)

    rec = f(*(pad(x) for x in (q_init, q_null, p0, R_d, radius, wrench)))
    return jax.tree.map(lambda x: np.asarray(x[:n]), rec)


def _home_pose(robot):
    tgt = Target.hold(robot, robot.q0)
    return np.asarray(tgt.p_world_ee), np.asarray(tgt.R_world_ee)


def _episodes(robot, n, q_init=None, q_null=None, radius=0.0, wrench=None):
    p0, R0 = _home_pose(robot)
    q0 = np.tile(robot.q0, (n, 1))
    return (
        q0 if q_init is None else q_init,
        q0 if q_null is None else q_null,
        np.tile(p0, (n, 1)),
        np.tile(R0, (n, 1, 1)),
        np.full(n, radius),
        np.zeros((n, 6)) if wrench is None else wrench,
    )


DYNAMIC = nsi_jax.ControllerConfig()
KINEMATIC = nsi_jax.ControllerConfig(projector="kinematic")
FEEDFORWARD = nsi_jax.ControllerConfig(feedforward=True)


def test_stiffness_is_realized():
    """10 N along x, y, z and 1 Nm about x, y, z at the flange settle to K⁻¹F within 2 %.

    At equilibrium Jᵀ(K x̃ − F) = P τ₀ and range(Jᵀ) ∩ range(P) = {0}, so K x̃ = F exactly
    (gravity is compensated with the simulator's own model); 2 % leaves room for the residual
    motion after 3 s of critically damped settling and float32 rounding.
    """
    robot = nsi_jax.load_robot("panda")
    wrench = np.vstack([10.0 * np.eye(6)[:3], 1.0 * np.eye(6)[3:]])
    rec = _run(DYNAMIC, *_episodes(robot, 6, wrench=wrench))
    K = np.diag([200.0] * 3 + [10.0] * 3)
    for i in range(6):
        expected = np.linalg.solve(K, wrench[i])  # [m | rad]
        got = np.concatenate([rec.e_pos_world[i, -1], rec.e_rot_world[i, -1]])
        err = np.linalg.norm(got - expected) / np.linalg.norm(expected)
        assert err < 0.02, (i, got, expected, err)


def test_nullspace_decoupling_dynamic_vs_kinematic(capsys):
    """A 0.3 rad posture error purely along the self-motion direction, from rest: the flange
    moves at least 5x less with the dynamically consistent projector than with the kinematic
    one, and well under 1 mm."""
    robot = nsi_jax.load_robot("panda")
    t = nsi_jax.terms(robot, nsi_jax.make_state(robot, robot.q0, np.zeros(7)))
    z = np.asarray(nullspace.basis_orthonormal(jnp.asarray(t.J)))[0]
    q_null = robot.q0 + 0.3 * z / np.abs(z).max()
    eps = _episodes(robot, 1, q_null=q_null[None])
    dev = {}
    for name, cfg in (("dynamic", DYNAMIC), ("kinematic", KINEMATIC)):
        rec = _run(cfg, *eps)
        dev[name] = 1e3 * np.linalg.norm(rec.e_pos_world[0], axis=-1).max()  # [mm]
        moved = np.abs(rec.q[0, -1] - robot.q0).max()
        assert moved > 0.1, f"{name}: null-space motion did not happen ({moved} rad)"
    with capsys.disabled():
        print(
            f"\npeak flange deviation: dynamic {dev['dynamic']:.4f} mm, "
            f"kinematic {dev['kinematic']:.3f} mm, ratio {dev['kinematic'] / dev['dynamic']:.1f}"
        )
    assert dev["dynamic"] < 1.0
    assert dev["kinematic"] >= 5 * dev["dynamic"]


@pytest.mark.slow
def test_convergence_from_random_offsets():
    """100 random offsets (joints ±0.15 rad around q0 hold a pose away from the target; the
    null posture is q0): position < 1 mm, rotation < 0.01 rad and null-space error < 0.01 rad
    after 3 s with the default gains."""
    robot = nsi_jax.load_robot("panda")
    rng = np.random.default_rng(0)
    n_total = 100
    worst = np.zeros(3)
    J0 = nsi_jax.terms(robot, nsi_jax.make_state(robot, robot.q0, np.zeros(7))).J
    z = np.asarray(nullspace.basis_orthonormal(jnp.asarray(J0)))[0]
    for start in range(0, n_total, BATCH):
        n = min(BATCH, n_total - start)
        q_init = robot.q0 + rng.uniform(-0.15, 0.15, (n, 7))
        rec = _run(DYNAMIC, *_episodes(robot, n, q_init=q_init))
        e_p = np.linalg.norm(rec.e_pos_world[:, -1], axis=-1)
        e_r = np.linalg.norm(rec.e_rot_world[:, -1], axis=-1)
        e_n = np.abs((rec.q[:, -1] - robot.q0) @ z)  # posture error along the self-motion
        worst = np.maximum(worst, [e_p.max(), e_r.max(), e_n.max()])
    assert worst[0] < 1e-3 and worst[1] < 0.01 and worst[2] < 0.01, worst


def test_feedforward_improves_circle_tracking(capsys):
    """10 cm circle at 0.5 Hz: RMS position error over t ∈ [1, 3] s (after the start
    transient) with feedforward ≤ 1/3 of without."""
    robot = nsi_jax.load_robot("panda")
    eps = _episodes(robot, 1, radius=0.1)
    rms = {}
    for name, cfg in (("without", DYNAMIC), ("with", FEEDFORWARD)):
        rec = _run(cfg, *eps)
        e = np.linalg.norm(rec.e_pos_world[0, 1000:], axis=-1)
        rms[name] = 1e3 * np.sqrt(np.mean(e**2))
    with capsys.disabled():
        print(
            f"\ncircle RMS error: without ff {rms['without']:.2f} mm, with ff {rms['with']:.2f} mm"
        )
    assert rms["with"] <= rms["without"] / 3
