"""Reverse-mode-friendly derivatives for three ``mujoco.mjx`` math helpers, installed at import.

MJX writes ``quat_to_mat``, ``quat_mul`` and ``matmul_unroll`` with one scalar index per use
(``q[1, 2]``, ``u[0]``, ``a[i, k]``: 16–27 of them per call). Reverse mode transposes every
index into a ``pad`` of the whole input, and the cotangent is the sum of those pads. On XLA
CPU, under a large ``vmap``, those pad sums dominate the backward pass of the physics step:
in the Panda's gradient program the ``quat_to_mat`` pads alone were ~18 % of the per-op
profile, ``quat_mul`` and ``matmul_unroll`` another ~8 %.

The installed functions keep MJX's own forward computation (values bit-identical to MJX's) and
take their derivative (``jax.custom_jvp``) from the forms below, which compute the same
products and sums from the elements of each input taken by ONE ``split`` (whose transpose is
one ``concatenate``). ``tests/test_mjx_autodiff.py`` checks the values, the gradients against
MJX's own autodiff, and that the backward graph has no ``pad`` left.

Installed for the mujoco-mjx version this project pins and tests (others are left untouched,
so a different MJX never runs code that was not checked against it). Set
``NSI_JAX_MJX_ORIGINAL=1`` before importing nsi_jax to keep MJX's own functions (e.g. to
compare). It replaces the module attributes ``mujoco.mjx._src.math.*``, which is how MJX's own
callers (``smooth.kinematics``, ``smooth.crb``, ``support.local_to_global``) look them up; it
changes them for every user of ``mujoco.mjx`` in the process, with the same values.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp


def _elements(x: jax.Array) -> list[jax.Array]:
    """Every entry of ``x`` as a 0-d array, row-major (``x.flat``), from one ``split``."""
    flat = jnp.reshape(x, (-1,))
    return [jnp.reshape(c, ()) for c in jnp.split(flat, flat.shape[0])]


TESTED_MJX_VERSIONS = ("3.17.0",)
DISABLE_ENV = "NSI_JAX_MJX_ORIGINAL"

# MJX's own functions, kept for comparison, and what install() put in their place.
originals: dict = {}
wrapped: dict = {}


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(3, 3) rotation matrix of the quaternion ``q`` (w, x, y, z); MJX's formula."""
    w, x, y, z = _elements(q)
    # the entries of MJX's outer(q, q) that its formula reads
    q00, q11, q22, q33 = w * w, x * x, y * y, z * z
    q01, q02, q03, q12, q13, q23 = w * x, w * y, w * z, x * y, x * z, y * z
    return jnp.array(
        [
            [q00 + q11 - q22 - q33, 2 * (q12 - q03), 2 * (q13 + q02)],
            [2 * (q12 + q03), q00 - q11 + q22 - q33, 2 * (q23 - q01)],
            [2 * (q13 - q02), 2 * (q23 + q01), q00 - q11 - q22 + q33],
        ]
    )


def quat_mul(u: jax.Array, v: jax.Array) -> jax.Array:
    """Hamilton product ``u v`` of two quaternions (w, x, y, z); MJX's formula."""
    u0, u1, u2, u3 = _elements(u)
    v0, v1, v2, v3 = _elements(v)
    return jnp.array(
        [
            u0 * v0 - u1 * v1 - u2 * v2 - u3 * v3,
            u0 * v1 + u1 * v0 + u2 * v3 - u3 * v2,
            u0 * v2 - u1 * v3 + u2 * v0 + u3 * v1,
            u0 * v3 + u1 * v2 - u2 * v1 + u3 * v0,
        ]
    )


def matmul_unroll(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for small static shapes, summed term by term in MJX's order."""
    n, k = a.shape
    m = b.shape[1]
    ea, eb = _elements(a), _elements(b)
    rows = []
    for i in range(n):
        row = []
        for j in range(m):
            s = 0.0
            for kk in range(k):
                s += ea[i * k + kk] * eb[kk * m + j]
            row.append(s)
        rows.append(row)
    return jnp.array(rows)


# MJX helper name -> the form its derivative comes from (the one list of what is replaced)
_DERIVATIVES = {"quat_to_mat": quat_to_mat, "quat_mul": quat_mul, "matmul_unroll": matmul_unroll}
REPLACED = tuple(_DERIVATIVES)


def _values_of(original, derivative):
    """A function with ``original``'s values and ``derivative``'s JVP (the same function)."""
    f = jax.custom_jvp(original)

    def jvp(primals, tangents):
        return original(*primals), jax.jvp(derivative, primals, tangents)[1]

    f.defjvp(jvp)
    return f


def install() -> bool:
    """Give MJX's helpers the derivatives above (idempotent). Returns whether they are
    installed: False for an untested mujoco-mjx version or with ``NSI_JAX_MJX_ORIGINAL=1``."""
    from importlib.metadata import version

    from mujoco.mjx._src import math as mjx_math

    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return False
    if version("mujoco-mjx") not in TESTED_MJX_VERSIONS:
        return False
    for name, derivative in _DERIVATIVES.items():
        if getattr(mjx_math, name) is wrapped.get(name):
            continue
        originals[name] = getattr(mjx_math, name)
        wrapped[name] = _values_of(originals[name], derivative)
        setattr(mjx_math, name, wrapped[name])
    return True


def installed() -> bool:
    from mujoco.mjx._src import math as mjx_math

    return all(n in wrapped and getattr(mjx_math, n) is wrapped[n] for n in REPLACED)
