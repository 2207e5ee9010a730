"""Principal square root of a symmetric positive semi-definite matrix, and its derivative.

:func:`spd_sqrtm` is a scaled coupled Newton–Schulz iteration (matrix products only: fast under
a large ``vmap``, finite derivatives at repeated and zero eigenvalues).

Its derivative is the Fréchet derivative ``L(A, E)`` of the square root, the X with
``S X + X S = E`` for ``S = A^½``; here it is the forward-mode derivative (jvp) of the same
iteration, which converges to it. For symmetric A this linear map is self-adjoint
(Daleckii–Krein: ``L(E) = Q (F ∘ Qᵀ E Q) Qᵀ`` with F symmetric), so the reverse-mode
derivative (vjp) of a cotangent G is ``L(A, G)`` again: one more forward-mode pass of the
iteration, instead of reverse-mode autodiff through the iteration (which stores every
iteration's matrices and transposes every product: ~19x the forward cost of a 7×7 root at
batch 1024, against ~3x for the forward-mode pass; measured). That is what the primitive
``frechet_p`` below encodes: ``L(A, E)``, linear in E, whose transpose is itself.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from . import linalg as la

_TINY = 1e-12

# The name of spd_sqrtm's result in a jax.checkpoint: a checkpoint policy that saves it
# (jax.checkpoint_policies.save_only_these_names(CHECKPOINT_NAME)) lets the backward pass's
# recomputation skip the iteration (see nsi_jax.simulation.loop.run_episode).
CHECKPOINT_NAME = "nsi_jax_sqrtm"

# Eigenvalue spread λ_max/λ_min of the matrix that the square root resolves to the dtype's
# precision (float32 cannot resolve wider spreads anyway). For natural frequencies this is
# ω_max/ω_min ≤ 1e3 (float32) / 1e4 (float64). Wider spreads leave the smallest square roots
# too small (the softest modes under-damped), never NaN.
SQRTM_SPREAD = {jnp.dtype(jnp.float32): 1e6, jnp.dtype(jnp.float64): 1e8}


@functools.cache
def _newton_schulz_scalings(spread: float, tol: float, k: int) -> tuple[float, ...]:
    """Static scaling factors α_k of the scaled Newton–Schulz iteration (Chen & Chow 2014).

    The iteration is the Newton–Schulz sign iteration ``X ← ½ α X (3 − α² X²)`` applied to
    ``[[0, A], [I, 0]]`` (whose sign is ``[[0, A^½], [A^-½, 0]]``). With the spectrum of X in
    [l, 1], ``α = √(3 / (1 + l + l²))`` maps both ends to the same value, the new lower bound
    ``l ← ½ α (3 − α²)``; α → 1 (plain Newton–Schulz) as l → 1. l₀ follows from the spread.
    """
    lo = (1.0 / (spread * k**0.5)) ** 0.5  # ‖A‖_F ≤ √k λ_max for a (k, k) matrix
    alphas = []
    while 1.0 - lo > tol:
        a = (3.0 / (1.0 + lo + lo * lo)) ** 0.5
        alphas.append(a)
        lo = 0.5 * a * (3.0 - a * a)
    return (*alphas, 1.0)


def _iterate(A: jax.Array) -> jax.Array:
    """The Newton–Schulz iteration on a symmetric (k, k) ``A``; symmetric result."""
    k = A.shape[0]
    dtype = jnp.dtype(A.dtype)
    eye = jnp.eye(k, dtype=dtype)
    c = jnp.sqrt(jnp.sum(A * A) + _TINY)
    alphas = _newton_schulz_scalings(SQRTM_SPREAD.get(dtype, 1e8), float(jnp.finfo(dtype).eps), k)

    def step(YZ, a):
        Y, Z = YZ
        T = (1.5 * a) * eye - (0.5 * a**3) * la.matmul(Z, Y)
        return (la.matmul(Y, T), la.matmul(T, Z)), None

    # a scan over the static factors (not unrolled): small graphs to compile, also for
    # jacfwd/jacrev of the whole law
    (Y, _), _ = jax.lax.scan(step, (A / c, eye), jnp.asarray(alphas, dtype))
    Y = jnp.sqrt(c) * Y
    return 0.5 * (Y + Y.T)


def _sym(X: jax.Array) -> jax.Array:
    return 0.5 * (X + jnp.swapaxes(X, -1, -2))


def _frechet_one(A: jax.Array, E: jax.Array) -> jax.Array:
    """L(A, E) for one (k, k) A and E: the jvp of the iteration along sym(E)."""
    return jax.jvp(_iterate, (A,), (_sym(E),))[1]


def _frechet(A: jax.Array, E: jax.Array) -> jax.Array:
    """L(A, E) for A (*b, k, k) and E (*b, *d, k, k): the d axes are directions at the same A
    (vmap over forward-mode directions), so the iteration on A itself runs once per A."""
    f = _frechet_one
    for _ in range(E.ndim - A.ndim):
        f = jax.vmap(f, in_axes=(None, 0))
    for _ in range(A.ndim - 2):
        f = jax.vmap(f)
    return f(A, E)


frechet_p = Primitive("nsi_jax_sqrtm_frechet")
frechet_p.def_impl(_frechet)
frechet_p.def_abstract_eval(lambda A, E: jax.core.ShapedArray(E.shape, E.dtype))
mlir.register_lowering(frechet_p, mlir.lower_fun(_frechet, multiple_results=False))


def _frechet_transpose(ct, A, E):
    # self-adjoint in E (A is never a linear input here: it is the point of linearization)
    assert not ad.is_undefined_primal(A) and ad.is_undefined_primal(E)
    if type(ct) is ad.Zero:
        return None, ad.Zero(E.aval)
    return None, frechet_p.bind(A, ct)


def _frechet_jvp(primals, tangents):
    A, E = primals
    dA, dE = tangents
    out = frechet_p.bind(A, E)
    if type(dA) is ad.Zero:  # linear in E
        dout = ad.Zero(out.aval) if type(dE) is ad.Zero else frechet_p.bind(A, dE)
        return out, dout
    dA, dE = (ad.instantiate_zeros(t) for t in (dA, dE))
    return out, jax.jvp(_frechet, (A, E), (dA, dE))[1]  # second order: plain autodiff


def _frechet_batch(args, dims):
    """A new batch axis goes first when A has it; when only E has it, it is a direction at
    the same A and goes after A's batch axes."""
    A, E = args
    dA, dE = dims
    if dA is None:
        return frechet_p.bind(A, jnp.moveaxis(E, dE, A.ndim - 2)), A.ndim - 2
    size = A.shape[dA]
    A = jnp.moveaxis(A, dA, 0)
    E = jnp.broadcast_to(E, (size, *E.shape)) if dE is None else jnp.moveaxis(E, dE, 0)
    return frechet_p.bind(A, E), 0


ad.primitive_jvps[frechet_p] = _frechet_jvp
ad.primitive_transposes[frechet_p] = _frechet_transpose
batching.primitive_batchers[frechet_p] = _frechet_batch


@jax.custom_jvp
def _sqrtm_sym(A: jax.Array) -> jax.Array:
    return _iterate(A)


@_sqrtm_sym.defjvp
def _sqrtm_sym_jvp(primals, tangents):
    (A,), (E,) = primals, tangents
    return _sqrtm_sym(A), frechet_p.bind(A, E)


def spd_sqrtm(A: jax.Array) -> jax.Array:
    """Principal square root of a symmetric positive semi-definite matrix (k, k).

    Scaled coupled Newton–Schulz iteration on ``A / c``, ``c = ‖A‖_F`` (every eigenvalue in
    (0, 1]): ``T = ½ α (3I − α² Z Y)``, ``Y ← Y T``, ``Z ← T Z``; ``Y → (A/c)^½``,
    ``Z → (A/c)^-½`` (Higham, "Functions of Matrices", 2008, §6.3 for the unscaled form).
    Matrix products only — no eigenvectors — so it is fast under a large ``vmap``, and its
    derivative is finite at repeated eigenvalues (isotropic K) and at zero ones: forward mode
    is the jvp of the iteration, reverse mode the same linear map (self-adjoint: see the module
    docstring). 12 (float32) / 16 (float64) steps (7×7) reach the dtype's precision for
    eigenvalue spreads up to :data:`SQRTM_SPREAD`. The result is named
    :data:`CHECKPOINT_NAME` for checkpoint policies.
    """
    return checkpoint_name(_sqrtm_sym(0.5 * (A + A.T)), CHECKPOINT_NAME)
