"""Damping design (math.md, "Damping design").

Three ways to get a damping matrix D from a stiffness K (all pure, one arm, any dimension k):

* absolute: D given.
* unit mass (Franka family): ``D = diag(2 ξ_i √K_ii)``: a damping ratio per axis as if each
  axis had unit mass.
* inertia aware (Albu-Schäffer et al. 2003, "double diagonalization"): with the inertia Λ seen
  by the coordinates, find Q with ``Λ = Q Qᵀ`` and ``K = Q K₀ Qᵀ`` (K₀ diagonal), then
  ``D₁ = Q diag(2 √k₀ᵢ) Qᵀ`` (critical damping of every decoupled mode). With ``Λ = F Fᵀ``
  (a Cholesky factor) this is ``D₁ = 2 F sqrtm(F⁻¹ K F⁻ᵀ) Fᵀ``: no eigenvectors of a
  generalized problem are needed. ``sqrtm`` is a Newton–Schulz iteration (matrix products
  only), so its derivative stays finite when eigenvalues repeat (isotropic K, the common case).
  Per-axis ratios are applied as ``D = diag(√ξ) D₁ diag(√ξ)`` (exact ``ξ D₁`` for equal ξ; the
  diagonal entries scale by ξ_i).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import linalg as la

_TINY = 1e-12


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


def spd_sqrtm(A: jax.Array) -> jax.Array:
    """Principal square root of a symmetric positive semi-definite matrix (k, k).

    Scaled coupled Newton–Schulz iteration on ``A / c``, ``c = ‖A‖_F`` (every eigenvalue in
    (0, 1]): ``T = ½ α (3I − α² Z Y)``, ``Y ← Y T``, ``Z ← T Z``; ``Y → (A/c)^½``,
    ``Z → (A/c)^-½`` (Higham, "Functions of Matrices", 2008, §6.3 for the unscaled form).
    Matrix products only — no eigenvectors — so it is fast under a large ``vmap``, and its
    derivative (plain autodiff of the fixed iteration, a polynomial in A) is finite at repeated
    eigenvalues (isotropic K) and at zero ones. 12 (float32) / 16 (float64) steps (7×7) reach
    the dtype's precision for eigenvalue spreads up to :data:`SQRTM_SPREAD`.
    """
    k = A.shape[0]
    dtype = jnp.dtype(A.dtype)
    A = 0.5 * (A + A.T)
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


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """√x for x ≥ 0 with a finite derivative at 0 (where the true one is infinite)."""
    return jnp.sqrt(jnp.maximum(x, 0.0) + _TINY)


def unit_mass_damping(K: jax.Array, zeta: jax.Array) -> jax.Array:
    """``diag(2 ξ_i √K_ii)`` (k, k); K (k, k) [N/m | Nm/rad], ξ scalar or (k,) → [N s/m ...]."""
    zeta = jnp.broadcast_to(zeta, K.shape[:1])
    return jnp.diag(2.0 * zeta * _safe_sqrt(jnp.diagonal(K)))


def _ratio_scaling(D1: jax.Array, zeta: jax.Array) -> jax.Array:
    s = jnp.sqrt(jnp.broadcast_to(zeta, D1.shape[:1]))
    return s[:, None] * D1 * s[None, :]


def inertia_damping(K: jax.Array, inertia: jax.Array, zeta: jax.Array) -> jax.Array:
    """Double-diagonalization damping for ``inertia`` (k, k) SPD (e.g. the joint inertia M).

    ``D = diag(√ξ) · 2 F sqrtm(F⁻¹ K F⁻ᵀ) Fᵀ · diag(√ξ)`` with ``inertia = F Fᵀ`` (Cholesky).
    """
    F = la.cholesky(0.5 * (inertia + inertia.T))
    B = la.solve_lower(F, la.solve_lower(F, K).T)  # F⁻¹ K F⁻ᵀ
    D1 = 2.0 * la.matmul(la.matmul(F, spd_sqrtm(B)), F.T)
    return _ratio_scaling(0.5 * (D1 + D1.T), zeta)


def inertia_damping_from_inverse(
    K: jax.Array, inertia_inv: jax.Array, zeta: jax.Array
) -> jax.Array:
    """Same design when the inverse inertia is what is at hand (task space: ``A = J M⁻¹ Jᵀ``).

    With ``A = L Lᵀ`` (Cholesky), ``Λ = A⁻¹ = L⁻ᵀ L⁻¹``, so ``F = L⁻ᵀ`` and
    ``D₁ = 2 L⁻ᵀ sqrtm(Lᵀ K L) L⁻¹`` (triangular solves; Λ itself is never formed).
    """
    L = la.cholesky(0.5 * (inertia_inv + inertia_inv.T))
    S = spd_sqrtm(la.matmul(la.matmul(L.T, K), L))
    X = la.solve_lower_t(L, S)  # L⁻ᵀ S
    D1 = 2.0 * la.solve_lower_t(L, X.T).T  # (L⁻ᵀ (L⁻ᵀ S)ᵀ)ᵀ = L⁻ᵀ S L⁻¹
    return _ratio_scaling(0.5 * (D1 + D1.T), zeta)


def task_inverse_inertia(J: jax.Array, M: jax.Array, damping: float = 0.0) -> jax.Array:
    """``J M⁻¹ Jᵀ + damping² I`` (6, 6) by a Cholesky solve with M."""
    A = la.matmul(J, la.spd_solve(M, J.T))
    return 0.5 * (A + A.T) + jnp.square(damping) * jnp.eye(J.shape[0], dtype=J.dtype)
