"""Hand-written Adam (tuning.adam) against the textbook update (Kingma & Ba 2015, Algorithm 1).

Precision tests run in float64 (x64 scoped to each test with the ``x64`` fixture) and compare
with a numpy transcription of Algorithm 1; tolerances are stated inline.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from nsi_jax.errors import ConfigError
from tuning.adam import adam, cosine_decay, warmup_cosine


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def textbook_adam(theta, grads_per_step, lrs, b1=0.9, b2=0.999, eps=1e-8, clip=None):
    """Algorithm 1 of Kingma & Ba in numpy float64, for a list of parameter arrays."""
    theta = [np.array(t, np.float64) for t in theta]
    m = [np.zeros_like(t) for t in theta]
    v = [np.zeros_like(t) for t in theta]
    history = []
    for t, (grads, lr) in enumerate(zip(grads_per_step, lrs, strict=True), start=1):
        grads = [np.asarray(g, np.float64) for g in grads]
        if clip is not None:
            norm = np.sqrt(sum(np.sum(g * g) for g in grads))
            if norm > clip:
                grads = [g * (clip / norm) for g in grads]
        for i, g in enumerate(grads):
            m[i] = b1 * m[i] + (1 - b1) * g
            v[i] = b2 * v[i] + (1 - b2) * g * g
            m_hat = m[i] / (1 - b1**t)
            v_hat = v[i] / (1 - b2**t)
            theta[i] = theta[i] - lr * m_hat / (np.sqrt(v_hat) + eps)
        history.append([x.copy() for x in theta])
    return history


def _params(rng, dtype):
    return {
        "a": jnp.asarray(rng.normal(size=(3,)), dtype),
        "b": {"w": jnp.asarray(rng.normal(size=(2, 2)), dtype)},
    }


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_one_step_equals_textbook(x64):
    """One step on a dict pytree equals Algorithm 1 to 1e-7 absolute (float64; it agrees to
    rounding, ~1e-16)."""
    rng = np.random.default_rng(0)
    params = _params(rng, jnp.float64)
    grads = jax.tree_util.tree_map(lambda p: jnp.asarray(rng.normal(size=p.shape) * 3.0), params)
    opt = adam(1e-2, b1=0.8, b2=0.99, eps=1e-6)
    state = opt.init(params)
    updates, state = opt.update(grads, state, params)
    new = tuning.apply_updates(params, updates)
    (want,) = textbook_adam(_leaves(params), [_leaves(grads)], [1e-2], b1=0.8, b2=0.99, eps=1e-6)
    for got, w in zip(_leaves(new), want, strict=True):
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, w, rtol=0, atol=1e-7)
        np.testing.assert_allclose(got, w, rtol=1e-13, atol=1e-15)
    assert int(state.count) == 1


def test_multi_step_with_schedule_and_clipping_equals_textbook(x64):
    """12 steps, a warm-up cosine schedule (α from the count before each step) and global-norm
    clipping active on some steps only: every iterate equals the textbook to 1e-12 relative."""
    rng = np.random.default_rng(1)
    params = _params(rng, jnp.float64)
    steps = 12
    scales = [0.1, 5.0, 0.3, 20.0] * 3  # gradient norms below and above the clip norm 1.0
    grads_seq = [
        jax.tree_util.tree_map(lambda p, s=s: jnp.asarray(rng.normal(size=p.shape) * s), params)
        for s in scales
    ]
    schedule = tuning.warmup_cosine(0.05, warmup_steps=3, total_steps=10, init_fraction=0.1)
    lrs = [float(schedule(jnp.asarray(t))) for t in range(steps)]
    # α(0) = 0.1 · peak, α(warm-up) = peak, α(total) = final_fraction · peak = 0
    np.testing.assert_allclose(lrs[0], 0.005, rtol=1e-7)
    np.testing.assert_allclose(lrs[3], 0.05, rtol=1e-7)
    np.testing.assert_allclose(lrs[10], 0.0, atol=1e-9)
    opt = adam(schedule, clip_global_norm=1.0)
    state = opt.init(params)
    step = jax.jit(opt.update)
    want = textbook_adam(_leaves(params), [_leaves(g) for g in grads_seq], lrs, clip=1.0)
    for t in range(steps):
        updates, state = step(grads_seq[t], state, params)
        params = tuning.apply_updates(params, updates)
        for got, w in zip(_leaves(params), want[t], strict=True):
            np.testing.assert_allclose(got, w, rtol=1e-12, atol=1e-14)


def test_clip_by_global_norm():
    """Above the norm: scaled to it (1e-6 relative, float32), direction kept; below: unchanged
    bit for bit; at zero: zero with a finite gradient."""
    tree = {"x": jnp.array([3.0, 4.0]), "y": (jnp.array([12.0]),)}  # global norm 13
    clipped = tuning.clip_by_global_norm(tree, 1.0)
    np.testing.assert_allclose(float(tuning.global_norm(clipped)), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(clipped["x"]), [3 / 13, 4 / 13], rtol=1e-6)
    same = tuning.clip_by_global_norm(tree, 20.0)
    for a, b in zip(_leaves(same), _leaves(tree), strict=True):
        assert np.array_equal(a, b)
    zero = {"x": jnp.zeros(2)}
    assert np.array_equal(np.asarray(tuning.clip_by_global_norm(zero, 1.0)["x"]), np.zeros(2))
    g = jax.grad(lambda x: jnp.sum(tuning.clip_by_global_norm({"x": x}, 1.0)["x"]))(jnp.zeros(2))
    assert np.all(np.isfinite(np.asarray(g)))


def test_adam_clip_limits_the_first_moment():
    """With clipping at c, the first moment after one step is (1 − β₁) · c · g/‖g‖ (1e-6)."""
    opt = adam(1e-3, clip_global_norm=2.0)
    g = {"x": jnp.array([30.0, 40.0])}
    _, state = opt.update(g, opt.init(g))
    want = 0.1 * 2.0 * np.array([0.6, 0.8])
    np.testing.assert_allclose(np.asarray(state.mu["x"]), want, rtol=1e-6)


def test_schedules():
    """Cosine decay and warm-up cosine at their key points (1e-6 relative, float32)."""
    s = tuning.cosine_decay(1.0, 100, final_fraction=0.1)
    for t, want in [(0, 1.0), (50, 0.55), (100, 0.1), (1000, 0.1)]:
        np.testing.assert_allclose(float(s(jnp.asarray(t))), want, rtol=1e-6)
    w = tuning.warmup_cosine(2.0, warmup_steps=10, total_steps=110, final_fraction=0.5)
    for t, want in [(0, 0.0), (5, 1.0), (10, 2.0), (60, 1.5), (110, 1.0), (500, 1.0)]:
        np.testing.assert_allclose(float(w(jnp.asarray(t))), want, rtol=1e-6, atol=1e-7)
    assert float(tuning.constant(0.3)(jnp.asarray(7))) == pytest.approx(0.3)


def rosenbrock(p):
    return (1.0 - p["x"]) ** 2 + 100.0 * (p["y"] - p["x"] ** 2) ** 2


def _minimize(opt, steps):
    @jax.jit
    def run(p):
        def body(carry, _):
            p, s = carry
            u, s = opt.update(jax.grad(rosenbrock)(p), s, p)
            return (tuning.apply_updates(p, u), s), None

        (p, _), _ = jax.lax.scan(body, (p, opt.init(p)), None, length=steps)
        return p

    return run({"x": jnp.float32(-1.2), "y": jnp.float32(1.0)})


@pytest.mark.parametrize(
    "name, schedule, steps",
    [("cosine", tuning.cosine_decay(0.1, 5000, 1e-3), 5000), ("constant", 0.02, 10000)],
)
def test_converges_on_rosenbrock(name, schedule, steps):
    """From (−1.2, 1), float32: within 1e-3 of the minimum (1, 1) after 5000 steps (cosine decay
    0.1 → 1e-4; measured error ~5e-7) and 10000 steps (constant α = 0.02; measured ~1e-4)."""
    p = _minimize(adam(schedule), steps)
    err = max(abs(float(p["x"]) - 1.0), abs(float(p["y"]) - 1.0))
    assert err < 1e-3, (name, float(p["x"]), float(p["y"]))


def test_jit_no_retrace_across_steps():
    """A jitted step (with a schedule reading the traced count) is traced once for 5 steps."""
    traces = []
    opt = adam(tuning.cosine_decay(0.1, 10, 0.1), clip_global_norm=1.0)

    @jax.jit
    def step(params, state):
        traces.append(1)
        updates, state = opt.update(jax.grad(rosenbrock)(params), state, params)
        return tuning.apply_updates(params, updates), state

    params = {"x": jnp.float32(0.0), "y": jnp.float32(0.0)}
    state = opt.init(params)
    for _ in range(5):
        params, state = step(params, state)
    assert len(traces) == 1
    assert int(state.count) == 5


class _Pair(NamedTuple):
    w: jax.Array
    b: jax.Array


def test_namedtuple_params_and_state_save_restore_bit_exact(tmp_path):
    """NamedTuple parameters work; the state saved leaf by leaf with numpy and restored gives the
    same next update bit for bit (float32), with dtypes kept (count int32)."""
    rng = np.random.default_rng(2)
    params = _Pair(jnp.asarray(rng.normal(size=(2, 3)), jnp.float32), jnp.zeros(3, jnp.float32))
    opt = adam(tuning.warmup_cosine(0.1, 2, 20))
    state = opt.init(params)
    step = jax.jit(opt.update)

    def draw(p):
        return jnp.asarray(rng.normal(size=p.shape), p.dtype)

    grads = [jax.tree_util.tree_map(draw, params) for _ in range(4)]
    for g in grads[:3]:
        updates, state = step(g, state, params)
        params = tuning.apply_updates(params, updates)
    assert isinstance(params, _Pair) and isinstance(state, tuning.AdamState)
    assert isinstance(state.mu, _Pair)

    leaves, treedef = jax.tree_util.tree_flatten(state)
    np.savez(tmp_path / "state.npz", *[np.asarray(x) for x in leaves])
    with np.load(tmp_path / "state.npz") as f:
        restored = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(f[f"arr_{i}"]) for i in range(len(leaves))]
        )
    assert restored.count.dtype == jnp.int32 and int(restored.count) == 3
    for a, b in zip(_leaves(state), _leaves(restored), strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    u1, s1 = step(grads[3], state, params)
    u2, s2 = step(grads[3], restored, params)
    for a, b in zip(_leaves((u1, s1)), _leaves((u2, s2)), strict=True):
        assert a.tobytes() == b.tobytes()


def test_zero_gradient_leaf_never_moves():
    """A leaf whose gradient is always 0 (a frozen group) keeps its value bit for bit."""
    opt = adam(0.1)
    params = {"free": jnp.array([1.0, 2.0]), "frozen": jnp.array([0.3, -0.7])}
    state = opt.init(params)
    for i in range(3):
        grads = {"free": jnp.array([1.0, -2.0]) * (i + 1), "frozen": jnp.zeros(2)}
        updates, state = opt.update(grads, state)
        params = tuning.apply_updates(params, updates)
    assert np.asarray(params["frozen"]).tobytes() == np.array([0.3, -0.7], np.float32).tobytes()
    assert not np.allclose(np.asarray(params["free"]), [1.0, 2.0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"learning_rate": -1.0}, "learning_rate"),
        ({"learning_rate": 0.1, "b1": 1.0}, "b1"),
        ({"learning_rate": 0.1, "b2": -0.1}, "b2"),
        ({"learning_rate": 0.1, "eps": 0.0}, "eps"),
        ({"learning_rate": 0.1, "clip_global_norm": 0.0}, "clip_global_norm"),
    ],
)
def test_bad_hyperparameters_raise_config_error(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        adam(**kwargs)


def test_bad_schedule_arguments_raise_config_error():
    with pytest.raises(ConfigError, match="decay_steps"):
        cosine_decay(0.1, 0)
    with pytest.raises(ConfigError, match="total_steps"):
        warmup_cosine(0.1, warmup_steps=10, total_steps=10)
    with pytest.raises(ConfigError, match="final_fraction"):
        cosine_decay(0.1, 10, final_fraction=1.5)
