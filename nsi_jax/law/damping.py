"""Damping design: damping matrices from stiffness, inertia and damping ratios.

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

import jax
import jax.numpy as jnp

from . import linalg as la
from .sqrtm import SQRTM_SPREAD, spd_sqrtm

__all__ = [
    "SQRTM_SPREAD",
    "inertia_damping",
    "inertia_damping_from_inverse",
    "spd_sqrtm",
    "task_inverse_inertia",
    "unit_mass_damping",
]

_TINY = 1e-12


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
