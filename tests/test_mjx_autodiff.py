"""nsi_jax.plant._mjx_autodiff: MJX's quat_to_mat, quat_mul and matmul_unroll with our derivatives.

The installed functions must give MJX's values bit for bit (they run MJX's own code forward),
gradients equal to MJX's own autodiff, and a backward graph free of the per-index ``pad`` ops
they exist to remove.

Gradient tolerances: float64 1e-14 relative to the largest entry (the same products and sums,
in another association at most: ~1 ulp per term of at most 3–4 terms); float32 4e-7 relative
(a few ulps: 2^-23 ≈ 1.2e-7).
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import math as mjx_math

from nsi_jax.plant import _mjx_autodiff as ours
from nsi_jax.plant._mjx import mjx  # noqa: F401  (installs the replacements)

CASES = {
    "quat_to_mat": lambda rng: (rng.standard_normal((64, 4)),),
    "quat_mul": lambda rng: (rng.standard_normal((64, 4)), rng.standard_normal((64, 4))),
    "matmul_unroll": lambda rng: (rng.standard_normal((64, 3, 3)), rng.standard_normal((64, 3, 3))),
}


def test_installed_for_the_pinned_mjx():
    assert ours.installed()
    for name in ours.REPLACED:
        assert getattr(mjx_math, name) is ours.wrapped[name]
        assert ours.originals[name].__module__ == "mujoco.mjx._src.math"


def test_install_is_idempotent():
    before, fns = dict(ours.originals), dict(ours.wrapped)
    assert ours.install()
    assert ours.originals == before and ours.wrapped == fns  # not wrapped twice


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_values_and_gradients_equal_mjx(name, dtype):
    rng = np.random.default_rng(7)
    tol = 1e-14 if dtype == "float64" else 4e-7
    with jax.enable_x64(dtype == "float64"):
        args = tuple(jnp.asarray(a, dtype) for a in CASES[name](rng))
        new, old = getattr(mjx_math, name), ours.originals[name]
        v_new = jax.jit(jax.vmap(new))(*args)
        v_old = jax.jit(jax.vmap(old))(*args)
        assert v_new.dtype == jnp.dtype(dtype)
        np.testing.assert_array_equal(v_new, v_old)  # MJX's own forward code
        # the split form the derivative comes from is the same function
        v_form = jax.jit(jax.vmap(getattr(ours, name)))(*args)
        np.testing.assert_allclose(v_form, v_old, rtol=0, atol=tol * np.abs(v_old).max())
        # gradient of a generic scalar of the output w.r.t. every input
        w = jnp.asarray(rng.standard_normal(v_old.shape), dtype)
        nargs = tuple(range(len(args)))

        def scalar(f):
            return lambda *a: jnp.sum(w * jax.vmap(f)(*a))

        g_new = jax.jit(jax.grad(scalar(new), argnums=nargs))(*args)
        g_old = jax.jit(jax.grad(scalar(old), argnums=nargs))(*args)
        for a, b in zip(g_new, g_old, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=tol * np.abs(b).max())


def _primitive_names(jaxpr) -> list[str]:
    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            names.extend(_primitive_names(sub))
    return names


@pytest.mark.parametrize("name", sorted(CASES))
def test_backward_has_no_pads(name):
    """The point of the replacement: MJX's forms transpose into one pad per index use."""
    args = tuple(jnp.asarray(a, jnp.float32) for a in CASES[name](np.random.default_rng(0)))

    def grad_jaxpr(f):
        def scalar(*a):
            return jnp.sum(jax.vmap(f)(*a))

        return jax.make_jaxpr(jax.grad(scalar, argnums=tuple(range(len(args)))))(*args).jaxpr

    old = _primitive_names(grad_jaxpr(ours.originals[name])).count("pad")
    new = _primitive_names(grad_jaxpr(getattr(mjx_math, name))).count("pad")
    assert old >= 8, f"MJX's {name} no longer has the per-index pads ({old}): re-measure"
    assert new == 0


def test_env_switch_keeps_mjx_original():
    code = (
        "import nsi_jax.plant._mjx; from nsi_jax.plant import _mjx_autodiff as o; "
        "from mujoco.mjx._src import math as m; "
        "print(o.installed(), type(m.quat_to_mat).__name__)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, ours.DISABLE_ENV: "1"},
        check=True,
    ).stdout.split()
    assert out == ["False", "function"]  # MJX's own (installed: a jax.custom_jvp)
