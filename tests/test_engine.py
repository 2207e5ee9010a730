"""The batched episode engine: determinism across chunk sizes and device counts, divergence
flagging and freezing, metric sanity, bad input."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, TEST_XLA_FLAGS

import nsi_jax
from nsi_jax import ConfigError
from nsi_jax.simulation import engine, loop, metrics
from nsi_jax.simulation.episodes import EpisodeSpec

# Short episodes (0.15 s) with strong pushes early on, so the metrics have something to show.
SPEC = EpisodeSpec.from_dict(
    {
        "timing": {"duration_s": 0.15},
        "pushes": {
            "count": 2,
            "force_N": [20, 60],
            "onset_s": [0.0, 0.05],
            "duration_s": [0.01, 0.03],
        },
        "randomization": {"payload_mass_kg": [0.0, 0.5], "initial_offset_rad": 0.05},
        "sensing": {"delay_steps": [0, 2], "qdot_noise_rad_s": 1e-3},
        "diverge_error_m": 0.2,
    }
)
N = 6


def _run(robot, gains, chunk):
    return engine.simulate(robot, gains, SPEC, jax.random.key(7), N, chunk_size=chunk)


@pytest.fixture(scope="module")
def results(panda):
    gains = nsi_jax.Gains.default(panda)
    return {c: _run(panda, gains, c) for c in (2, 4)}


def _assert_same(a, b, rtol=1e-5):
    """Chunking changes only the batch shape of the compiled call; float32 vector code may
    differ in the last bits between batch shapes, hence 1e-5 relative, not bit equality.
    Torque rates are differences of ~100 Nm torques divided by 1 ms: float32 rounding of τ
    (1.2e-7 · 87 Nm) becomes ~0.01 Nm/s there, hence an absolute 0.05 Nm/s."""
    for name in a.metrics._fields:
        atol = 0.05 if name == "peak_tau_rate_Nm_s" else 1e-7
        np.testing.assert_allclose(
            getattr(a.metrics, name), getattr(b.metrics, name), rtol=rtol, atol=atol, err_msg=name
        )
    np.testing.assert_allclose(a.envelope, b.envelope, rtol=rtol, atol=1e-6)


def test_chunk_size_does_not_change_results(results):
    _assert_same(results[2], results[4])
    assert results[2].metrics.rms_pos_m.shape == (N,)
    assert results[2].envelope.shape == (N, 15, 2)


def test_metrics_are_sane(results):
    m = results[4].metrics
    assert not m.diverged.any()
    assert np.all(np.isfinite(m.rms_pos_m)) and np.all(m.peak_pos_m >= m.rms_pos_m)
    assert np.all(m.peak_pos_m > 1e-4)  # 20-60 N pushes move the arm
    assert np.all(m.peak_tau_Nm <= np.asarray(nsi_jax.load_robot("panda").torque_limits) + 1e-3)
    assert np.all(m.rate_limit_excess == 0.0)  # SPEC has no torque-rate limit: nothing to weigh
    env_peak = results[4].envelope[:, :, 0].max(axis=1)
    np.testing.assert_allclose(env_peak, m.peak_pos_m, rtol=1e-5)
    agg = metrics.aggregate(m)
    assert agg["episodes"] == N and agg["diverged"] == 0
    assert agg["metrics"]["peak_pos_m"]["unit"] == "mm"
    np.testing.assert_allclose(
        agg["metrics"]["peak_pos_m"]["max"], 1e3 * m.peak_pos_m.max(), rtol=1e-6
    )


def test_traced_episodes_match_the_engine(panda, results):
    """``episode_fn(trace=True)`` runs the same closed loop: its metrics and envelope are the
    engine's for the same episodes (another batch shape, hence _assert_same's tolerance), and
    its per-step record starts at the episode's start posture, with SPEC's sensor noise on q̇
    only (no q noise: the measured q is the true one, bit for bit)."""
    res = results[2]
    eps = res.episodes._replace(noise_key=jax.random.wrap_key_data(res.episodes.noise_key))
    run = loop.episode_fn(panda, SPEC, nsi_jax.ControllerConfig(), 10, trace=True)
    out, tr = jax.jit(jax.vmap(run, in_axes=(None, 0)))(nsi_jax.Gains.default(panda), eps)
    _assert_same(res, out)
    steps, n = SPEC.timing.steps, panda.n
    for name in tr._fields:
        assert getattr(tr, name).shape == (N, steps, n), name
    np.testing.assert_array_equal(tr.q[:, 0], res.episodes.q_init)
    np.testing.assert_array_equal(tr.q_meas, tr.q)
    noise = np.asarray(tr.qdot_meas - tr.qdot)
    # N·T·n = 6300 draws of σ = 1e-3 rad/s: their std within ±10 % (≈ 11 standard errors)
    assert abs(noise.std() / SPEC.sensing.qdot_noise_rad_s - 1) < 0.1


def _raw_gains(panda, K_task):
    """Gains without validation (a tuner's raw step may produce anything)."""
    g = nsi_jax.Gains.default(panda)
    return nsi_jax.Gains(jnp.asarray(K_task, jnp.float32), g.D_task, g.K_null, g.D_null)


@pytest.mark.parametrize("kind", ["nan", "unstable"])
def test_divergence_is_flagged_and_frozen(panda, results, kind):
    """NaN gains (non-finite torque) or a negative stiffness (the arm runs away beyond
    diverge_error_m): every episode is flagged, nothing is NaN, and the aggregate reports the
    count instead of averaging garbage."""
    K = np.full((6, 6), np.nan) if kind == "nan" else -np.diag([4e4] * 3 + [1e3] * 3)
    res = _run(panda, _raw_gains(panda, K), 4)
    m = res.metrics
    assert m.diverged.all(), m.peak_pos_m
    assert np.all(m.diverged_step >= 0) and np.all(m.diverged_step < SPEC.timing.steps)
    if kind == "nan":  # the NaN torque reaches the plant after the sampled control delay
        np.testing.assert_array_equal(m.diverged_step, res.episodes.delay)
    for name in m._fields:
        assert np.all(np.isfinite(np.asarray(getattr(m, name), np.float64))), name
    assert np.all(np.isfinite(res.envelope))
    agg = metrics.aggregate(m)
    assert agg["diverged"] == N
    mixed = jax.tree.map(lambda a, b: np.concatenate([a, b]), results[4].metrics, m)
    agg = metrics.aggregate(mixed)
    assert agg["diverged"] == N and agg["episodes"] == 2 * N
    np.testing.assert_allclose(
        agg["metrics"]["peak_pos_m"]["max"], 1e3 * results[4].metrics.peak_pos_m.max(), rtol=1e-6
    )


def test_bad_arguments(panda):
    gains = nsi_jax.Gains.default(panda)
    with pytest.raises(ConfigError, match="episodes"):
        engine.simulate(panda, gains, SPEC, jax.random.key(0), 0)
    with pytest.raises(ConfigError, match="chunk_size"):
        engine.simulate(panda, gains, SPEC, jax.random.key(0), 2, chunk_size=0)
    with pytest.raises(ConfigError, match="remat"):
        loop.episode_fn(panda, SPEC, nsi_jax.ControllerConfig(), 10, remat=True)


def test_carry_bytes_counts_the_carry(panda):
    """What reverse mode keeps per step and episode: the physics state (qpos, qvel, act,
    qacc_warmstart, time; not the rest of MJX's data, which prepare() recomputes), the
    controller state, the torque delay line and the accumulators, and the damping update's two
    square roots (6 × 6 and n × n float32, saved by loop.STEP_POLICY). Two more delay steps add
    two rows of n float32 torques to the delay line; one more push adds its accumulators."""
    base = loop.carry_bytes(panda, SPEC)
    g0 = jnp.zeros(panda.n, panda.dtype)
    carry0 = loop.initial_carry(panda, SPEC, loop.physics_state(panda.data_template), g0)
    carry = sum(np.asarray(x).nbytes for x in jax.tree.leaves(carry0))
    assert base - carry == (6 * 6 + panda.n**2) * 4
    d = panda.data_template
    state = sum(np.asarray(getattr(d, f)).nbytes for f in ("qpos", "qvel", "act", "time"))
    state += np.asarray(d.qacc_warmstart).nbytes
    full = sum(np.asarray(x).nbytes for x in jax.tree.leaves(d))
    assert state < base < full
    lo, hi = SPEC.sensing.delay_steps
    longer = SPEC.replace(sensing=dataclasses.replace(SPEC.sensing, delay_steps=(lo, hi + 2)))
    assert loop.carry_bytes(panda, longer) - base == 2 * panda.n * 4
    more = SPEC.replace(pushes=dataclasses.replace(SPEC.pushes, count=SPEC.pushes.count + 1))
    assert loop.carry_bytes(panda, more) > base


_SHARDED = textwrap.dedent(
    """
    import nsi_jax, jax, numpy as np, sys
    sys.path.insert(0, {tests!r})
    from test_engine import SPEC, N
    from nsi_jax.simulation import engine
    assert len(jax.devices()) == 2, jax.devices()
    r = nsi_jax.load_robot("panda")
    g = nsi_jax.Gains.default(r)
    two = engine.simulate(r, g, SPEC, jax.random.key(7), N, chunk_size=4)
    np.savez({out!r}, two=two.metrics.rms_pos_m, two_env=two.envelope)
    """
)


def test_two_devices_equal_one(tmp_path, results):
    """Sharding the episode axis over 2 host devices gives the single-device numbers (this
    process's chunk-4 run; the child only compiles the sharded program)."""
    out = tmp_path / "sharded.npz"
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count=2 {TEST_XLA_FLAGS}"
    code = _SHARDED.format(tests=str(ROOT / "tests"), out=str(out))
    p = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert p.returncode == 0, p.stderr[-3000:]
    z = np.load(out)
    one = results[4]
    np.testing.assert_allclose(z["two"], one.metrics.rms_pos_m, rtol=1e-5, atol=1e-7)
    # per-device batches are 2 vs 4 wide, so float32 rounding differs: the rotation error from
    # float32 rotation matrices resolves ~1e-7 rad near zero, hence atol 1e-6 (m | rad)
    np.testing.assert_allclose(z["two_env"], one.envelope, rtol=1e-5, atol=1e-6)


def test_held_damping_changes_little(panda, results):
    """The default ControllerConfig holds the inertia-aware damping matrices for 10 steps
    (10 ms); recomputing them every step changes the episode metrics by little. Measured:
    position RMS / peak 0.02 %, null-space RMS 0.17 %, peak torque 0.36 %, peak torque rate
    0.59 %; tolerances about 10x that (torque rates and peaks are single-step maxima, the most
    sensitive)."""
    gains = nsi_jax.Gains.default(panda)
    every = nsi_jax.ControllerConfig(damping_update_steps=1)
    exact = engine.simulate(panda, gains, SPEC, jax.random.key(7), N, config=every, chunk_size=4)
    held = results[4].metrics
    for name, tol in (
        ("rms_pos_m", 0.005),
        ("peak_pos_m", 0.005),
        ("rms_null_rad", 0.02),
        ("peak_tau_Nm", 0.02),
        ("peak_tau_rate_Nm_s", 0.05),
    ):
        a, b = np.asarray(getattr(held, name)), np.asarray(getattr(exact.metrics, name))
        dev = np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-9))
        print(f"{name}: max relative difference held vs every step {dev:.2e}")
        assert dev < tol, name


def test_initial_carry_is_per_episode_and_unchanged():
    """loop.per_episode returns its tree bit for bit, and under vmap every leaf (zero-size
    ones included: jnp.where would hand those back unbatched) carries the episode axis, so
    vmap's scan rule batches the episode loop once instead of again per newly batched leaf
    (the tracing cost it avoids is reported in the issue notes, not timed here)."""
    tree = {
        "q": jnp.array([0.0, -0.0, 1.5], jnp.float32),
        "empty": jnp.zeros((0,), jnp.float32),
        "count": jnp.full((), -1, jnp.int32),
        "flag": jnp.zeros((), bool),
        "nan": jnp.array([np.nan, np.inf], jnp.float32),
    }
    anchor = jnp.ones((3, 7), jnp.float32)
    out = jax.jit(jax.vmap(lambda a: loop.per_episode(tree, a)))(anchor)
    for name, x in tree.items():
        got = np.asarray(out[name])
        assert got.shape == (3, *x.shape) and got.dtype == x.dtype, name
        want = np.broadcast_to(np.asarray(x), got.shape)
        assert got.tobytes() == want.tobytes(), name  # bit for bit, -0.0 and NaN included
    for x in tree.values():
        # out_axes=None is refused for an output that carries the batch axis
        with pytest.raises(ValueError):
            jax.vmap(lambda a, x=x: loop.per_episode(x, a), out_axes=None)(anchor)
        jax.vmap(lambda a, x=x: x, out_axes=None)(anchor)  # the plain leaf is not batched


def test_initial_carry_tangent_is_exactly_zero():
    """With gains, loop.per_episode gives every floating leaf a tangent w.r.t. them (so
    jvp's scan rule sees the carry's tangents from the first step) that is exactly zero, and
    hands back an exactly zero cotangent even for a NaN or infinite one (a diverging episode
    must not leak into the gains' gradient through the initial carry)."""
    tree = {"q": jnp.array([0.5, -1.0], jnp.float32), "n": jnp.int32(3)}
    gains = {"K": jnp.array([200.0, 10.0], jnp.float32), "D": jnp.float32(1.0)}
    anchor = jnp.ones(7, jnp.float32)

    def f(g):
        return loop.per_episode(tree, anchor, g)["q"]

    out, tangent = jax.jvp(f, (gains,), (jax.tree.map(jnp.ones_like, gains),))
    assert np.asarray(out).tobytes() == np.asarray(tree["q"]).tobytes()
    np.testing.assert_array_equal(tangent, 0.0)
    # the tangent is not a symbolic zero: it depends on the gains' tangent (a linear map)
    jaxpr = jax.make_jaxpr(lambda g, t: jax.jvp(f, (g,), (t,))[1])(gains, gains)
    assert any(e.primitive.name == "select_n" for e in jaxpr.eqns)
    _, vjp = jax.vjp(f, gains)
    for ct in (jnp.array([np.nan, 1.0]), jnp.array([np.inf, -np.inf])):
        (g_ct,) = vjp(ct.astype(jnp.float32))
        for leaf in jax.tree.leaves(g_ct):
            np.testing.assert_array_equal(leaf, 0.0)


def test_specs_that_differ_in_sampled_ranges_share_one_episode_program(panda):
    """episodes.program_spec drops only what the episode program does not read: the traced
    program (jaxpr and its constants) of SPEC and of SPEC with other sampled ranges (payload,
    friction, damping scale, pushes, the delay's low end) is the same, so the engine builds
    one program for both; a switch the program reads (payload off, a longer delay line)
    gives another."""
    from nsi_jax.simulation.episodes import RandomizationSpec, program_spec, sampler

    r = SPEC.randomization
    other = SPEC.replace(
        randomization=RandomizationSpec(
            payload_mass_kg=(0.6, 0.7), payload_com_m=0.03, initial_offset_rad=0.0
        ),
        pushes=dataclasses.replace(
            SPEC.pushes, force_N=(5.0, 9.0), onset_s=(0.01, 0.02), duration_s=(0.02, 0.04)
        ),
        sensing=dataclasses.replace(SPEC.sensing, delay_steps=(1, 2)),
    )
    assert other != SPEC and program_spec(other) == program_spec(SPEC)
    assert program_spec(program_spec(SPEC)) == program_spec(SPEC)
    gains = nsi_jax.Gains.default(panda)
    eps = sampler(SPEC, panda)(jax.random.key(0), jnp.arange(2))

    def traced(spec):
        fn = jax.vmap(loop.episode_fn(panda, spec, nsi_jax.ControllerConfig(), 10), (None, 0))
        closed = jax.make_jaxpr(fn)(gains, eps)
        return str(closed.jaxpr), [np.asarray(c).tobytes() for c in closed.consts]

    assert traced(other) == traced(program_spec(SPEC))
    cfg = nsi_jax.ControllerConfig()
    assert engine.batch_program(panda, other, cfg, 10, None) is engine.batch_program(
        panda, SPEC, cfg, 10, None
    )
    for switched in (
        SPEC.replace(randomization=dataclasses.replace(r, payload_mass_kg=(0.0, 0.0))),
        SPEC.replace(sensing=dataclasses.replace(SPEC.sensing, delay_steps=(0, 3))),
    ):
        assert program_spec(switched) != program_spec(SPEC)
