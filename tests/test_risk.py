"""Risk measures over episodes (tuning.risk): mean and CVaR_α against numpy, their gradients,
ties, the padding mask and the parser's errors. float32 unless stated; tolerances inline."""

from __future__ import annotations

import math
import subprocess
import sys
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from nsi_jax.errors import ConfigError
from tuning.risk import Risk


def worst_k(alpha: float, B: int) -> int:
    """ceil(α B) in exact arithmetic (α as written in decimal)."""
    return max(1, math.ceil(Fraction(str(alpha)) * B))


CASES = [(10, 0.3), (7, 0.1), (100, 0.05), (33, 0.1), (64, 0.25), (5, 0.999), (12, 1.0)]


def test_parse_risk():
    assert tuning.parse_risk("mean") == Risk("mean", 1.0)
    assert tuning.parse_risk(" CVaR:0.25 ") == Risk("cvar", 0.25)
    assert tuning.parse_risk("cvar:1") == Risk("cvar", 1.0)
    assert str(tuning.parse_risk("cvar:0.1")) == "cvar:0.1"
    assert tuning.parse_risk(str(Risk("cvar", 0.05))) == Risk("cvar", 0.05)
    r = Risk("cvar", 0.2)
    assert tuning.parse_risk(r) is r


@pytest.mark.parametrize(
    "text, match",
    [
        ("cvar:0", r"risk: 'cvar:0': the CVaR fraction must be in \(0, 1\]"),
        ("cvar:1.5", r"risk: 'cvar:1.5': the CVaR fraction must be in \(0, 1\]"),
        ("cvar:-0.1", r"must be in \(0, 1\]"),
        ("cvar:nan", r"must be in \(0, 1\]"),
        ("cvar:", "is not a number"),
        ("cvar:abc", "'abc' is not a number"),
        ("foo", "risk: unknown risk measure 'foo'; use 'mean' or 'cvar:α'"),
        ("mean:0.1", "unknown risk measure"),
        (0.1, "risk: expected a string"),
    ],
)
def test_parse_risk_errors(text, match):
    with pytest.raises(ConfigError, match=match) as e:
        tuning.parse_risk(text)
    assert "cvar:0.1" in str(e.value)  # every message shows a valid example


def test_risk_dataclass_validates():
    with pytest.raises(ConfigError, match="unknown kind"):
        Risk("var", 0.1)
    with pytest.raises(ConfigError, match=r"in \(0, 1\]"):
        Risk("cvar", 0.0)


@pytest.mark.parametrize("B, alpha", CASES)
def test_cvar_equals_numpy_mean_of_worst_k(B, alpha):
    """CVaR_α of B losses = numpy mean of the ceil(α B) largest (1e-6 relative), also through
    the masked path with every episode valid; Risk.count is exact ceil(α B)."""
    rng = np.random.default_rng(B)
    losses = rng.lognormal(size=B).astype(np.float32)
    k = worst_k(alpha, B)
    assert Risk("cvar", alpha).count(B) == k
    want = np.sort(losses)[::-1][:k].mean()
    got = tuning.aggregate(jnp.asarray(losses), f"cvar:{alpha}")
    np.testing.assert_allclose(float(got), want, rtol=1e-6)
    masked = tuning.aggregate(jnp.asarray(losses), f"cvar:{alpha}", valid=jnp.ones(B, bool))
    np.testing.assert_allclose(float(masked), want, rtol=1e-6)


def test_alpha_one_and_mean():
    """cvar:1 equals the mean, and "mean" is numpy's mean (1e-6 relative)."""
    losses = jnp.asarray(np.random.default_rng(0).normal(size=37), jnp.float32)
    m = float(np.mean(np.asarray(losses)))
    np.testing.assert_allclose(float(tuning.aggregate(losses, "cvar:1")), m, rtol=1e-6)
    np.testing.assert_allclose(float(tuning.aggregate(losses, "mean")), m, rtol=1e-6)
    np.testing.assert_allclose(float(tuning.aggregate(losses)), m, rtol=1e-6)


@pytest.mark.parametrize("masked", [False, True])
def test_cvar_gradient_is_1_over_k_on_the_worst_k(masked):
    """d CVaR / d loss = 1/k (1e-7) on the k worst episodes, exactly 0 elsewhere."""
    B, alpha = 20, 0.2
    losses = jnp.asarray(np.random.default_rng(1).permutation(B), jnp.float32)  # distinct
    k = worst_k(alpha, B)
    valid = jnp.ones(B, bool) if masked else None
    g = np.asarray(jax.grad(lambda x: tuning.aggregate(x, "cvar:0.2", valid))(losses))
    worst = np.argsort(-np.asarray(losses))[:k]
    np.testing.assert_allclose(g[worst], 1.0 / k, rtol=1e-7)
    rest = np.setdiff1d(np.arange(B), worst)
    assert np.all(g[rest] == 0.0)


@pytest.mark.parametrize("masked", [False, True])
def test_cvar_with_ties_has_finite_gradient(masked):
    """Ties across the k-th place: value = numpy's; gradient finite, ≥ 0, sums to 1 (1e-6) and
    is 1/k on exactly k episodes, all of them with a loss ≥ the k-th largest."""
    losses = jnp.asarray([1.0, 3.0, 3.0, 3.0, 0.5, 3.0, 2.0, 0.0, 3.0, 1.0], jnp.float32)
    k = worst_k(0.3, 10)  # 3 of the five tied 3.0s
    valid = jnp.ones(10, bool) if masked else None
    f = lambda x: tuning.aggregate(x, "cvar:0.3", valid)  # noqa: E731
    np.testing.assert_allclose(float(f(losses)), 3.0, rtol=1e-7)
    g = np.asarray(jax.grad(f)(losses))
    assert np.all(np.isfinite(g)) and np.all(g >= 0)
    np.testing.assert_allclose(g.sum(), 1.0, rtol=1e-6)
    assert np.count_nonzero(g) == k
    np.testing.assert_allclose(g[g > 0], 1.0 / k, rtol=1e-7)
    assert np.all(np.asarray(losses)[g > 0] == 3.0)


def test_valid_mask_excludes_padding_even_when_nan():
    """Invalid (padding) episodes, holding NaN / inf / huge losses, change neither the value nor
    the gradient of the valid ones (1e-6 relative) and get exactly zero gradient."""
    rng = np.random.default_rng(2)
    real = rng.lognormal(size=13).astype(np.float32)
    losses = np.concatenate([real, [np.nan, np.inf, 1e30]]).astype(np.float32)
    valid = np.arange(16) < 13
    for risk in ("mean", "cvar:0.25"):
        k = Risk.count(tuning.parse_risk(risk), 13)
        want = np.sort(real)[::-1][:k].mean()
        f = lambda x, risk=risk: tuning.aggregate(x, risk, jnp.asarray(valid))  # noqa: E731
        np.testing.assert_allclose(float(f(jnp.asarray(losses))), want, rtol=1e-6)
        g = np.asarray(jax.grad(f)(jnp.asarray(losses)))
        assert np.all(np.isfinite(g))
        assert np.all(g[13:] == 0.0)
        np.testing.assert_allclose(g.sum(), 1.0, rtol=1e-6)


def test_no_valid_episode_gives_nan_value_and_zero_gradient():
    losses = jnp.ones(4)
    valid = jnp.zeros(4, bool)
    for risk in ("mean", "cvar:0.5"):
        f = lambda x, risk=risk: tuning.aggregate(x, risk, valid)  # noqa: E731
        assert np.isnan(float(f(losses)))
        g = np.asarray(jax.grad(f)(losses))
        assert np.all(g == 0.0)


def test_jit_and_float64():
    """Under jit (risk static) the value matches eager; float64 values agree with numpy to 1e-14
    (x64 scoped)."""
    losses = np.random.default_rng(3).normal(size=50)
    f = jax.jit(lambda x, v: tuning.aggregate(x, "cvar:0.1", v))
    np.testing.assert_allclose(
        float(f(jnp.asarray(losses, jnp.float32), jnp.ones(50, bool))),
        float(tuning.aggregate(jnp.asarray(losses, jnp.float32), "cvar:0.1")),
        rtol=1e-7,
    )
    with jax.enable_x64(True):
        got = tuning.aggregate(jnp.asarray(losses), "cvar:0.1")
        assert got.dtype == jnp.float64
        np.testing.assert_allclose(float(got), np.sort(losses)[::-1][:5].mean(), rtol=1e-14)


def test_bad_shapes_raise_config_error():
    with pytest.raises(ConfigError, match=r"losses: expected shape \(B,\)"):
        tuning.aggregate(jnp.ones((2, 3)), "mean")
    with pytest.raises(ConfigError, match=r"valid: expected shape \(3,\)"):
        tuning.aggregate(jnp.ones(3), "mean", jnp.ones(4, bool))


def test_parse_risk_imports_no_jax():
    """A command line can validate --risk before jax starts: ``import tuning`` and parse_risk
    import neither jax nor mujoco (checked in a fresh interpreter)."""
    code = (
        "import sys, tuning; tuning.parse_risk('cvar:0.1'); "
        "bad = [m for m in ('jax', 'mujoco') if m in sys.modules]; "
        "sys.exit(f'imported {bad}' if bad else 0)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_per_copy_gradients_equal_per_episode_gradients():
    """objective._per_copy_gradients (the gradient of the summed losses w.r.t. one copy of θ
    per episode) equals vmap(value_and_grad) on a scan whose carry starts independent of θ,
    and an episode with a non-finite loss leaves the others' gradients finite. float32;
    rtol 1e-6: the same operations, batched before or after differentiation."""
    from tuning import objective as ob

    def one(theta, ep):
        def step(c, x):
            c = c * theta["a"] + jnp.sin(theta["b"] * x) * ep
            return c, None

        c, _ = jax.lax.scan(step, jnp.zeros(3), jnp.linspace(0.0, 1.0, 20))
        loss = jnp.sum(c**2) + jnp.log(ep)  # log(0) = -inf: a non-finite episode
        return loss, {"c": c}

    theta = {"a": jnp.float32(0.9), "b": jnp.array([1.0, 2.0, 3.0], jnp.float32)}
    eps = jnp.array([0.5, 1.0, 0.0, 2.0], jnp.float32)
    got = jax.jit(ob._per_copy_gradients(one))(theta, eps)
    (loss, aux), grad = jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(None, 0))(
        theta, eps
    )
    np.testing.assert_allclose(got.loss, loss, rtol=1e-6)
    np.testing.assert_allclose(got.terms["c"], aux["c"], rtol=1e-6)
    for k in theta:
        assert got.grad[k].shape == (4, *theta[k].shape)
        np.testing.assert_allclose(got.grad[k], grad[k], rtol=1e-6, atol=1e-6)
    assert not np.isfinite(got.loss[2])
    finite = np.array([True, True, False, True])
    for k in theta:
        assert np.all(np.isfinite(np.asarray(got.grad[k])[finite])), k
