"""Null-space projectors built on damped pseudo-inverses of J (the robot-side controllers' form).

The robot-side controllers (franka_ros / franka_ros2 examples, M. Mayr's
Cartesian-Impedance-Controller, crisp_controllers) do not use a null-space basis Z: they project
with a *damped* pseudo-inverse computed by an SVD, ``A⁺_λ = V diag(σᵢ / (σᵢ² + λ²)) Uᵀ`` for
``A = U diag(σ) Vᵀ``. For a full-row-rank or not, any A this equals the Tikhonov form
``A⁺_λ = Aᵀ (A Aᵀ + λ² I)⁻¹ = (Aᵀ A + λ² I)⁻¹ Aᵀ`` (insert the SVD: ``Aᵀ(AAᵀ + λ²I)⁻¹ =
V Σᵀ (Σ Σᵀ + λ² I)⁻¹ Uᵀ``, whose diagonal is σᵢ / (σᵢ² + λ²)), so it is computed here with one
Cholesky solve of a 6×6 system — no SVD, no explicit inverse, finite gradients for λ > 0 also at
a singular J. Hence, with ``J⁺_λ = Jᵀ (J Jᵀ + λ² I)⁻¹``:

* kinematic (franka ``I − Jᵀ pinv_λ(Jᵀ)``, crisp ``I − pinv_λ(J) J``; both equal):
  ``P = I − Jᵀ (J⁺_λ)ᵀ = I − Jᵀ (J Jᵀ + λ² I)⁻¹ J`` (symmetric; with λ > 0 not idempotent and
  ``P Jᵀ = λ² Jᵀ (J Jᵀ + λ² I)⁻¹ ≠ 0``: it leaks null-space torque into the task, by a relative
  λ²/σ² along a task direction of singular value σ).
* dynamic (crisp ``I − Jᵀ J̄ᵀ`` with ``J̄ = M⁻¹ Jᵀ Mx`` and ``Mx = pinv_λ(J M⁻¹ Jᵀ)``):
  with ``A = J M⁻¹ Jᵀ`` (SPD, so its SVD is its eigendecomposition),
  ``Mx = A (A² + λ² I)⁻¹ = (A² + λ² I)⁻¹ A`` and ``P = I − Jᵀ Mx J M⁻¹`` (Khatib's projector
  with Λ = A⁻¹ replaced by its damped inverse; exact for λ = 0).

All functions are pure, for one arm (batch with ``jax.vmap``); J (6, n) [m/rad | 1],
M (n, n) [kg m²], λ in the units of the singular values of J (resp. of A = J M⁻¹ Jᵀ).
Precision: the dynamic form solves with ``A² + λ² I``, whose condition number is cond(A)²:
fine in float64, float32 loses digits for cond(A) ≳ 1e3.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import linalg as la


def _gram(J: jax.Array, lam: float) -> jax.Array:
    """``J Jᵀ + λ² I`` (m, m), symmetrized."""
    G = la.matmul(J, J.T)
    return 0.5 * (G + G.T) + jnp.square(lam) * jnp.eye(J.shape[0], dtype=J.dtype)


def damped_pinv(J: jax.Array, lam: float) -> jax.Array:
    """``J⁺_λ = Jᵀ (J Jᵀ + λ² I)⁻¹`` (n, m) = SVD form ``V diag(σ/(σ² + λ²)) Uᵀ``."""
    return la.spd_solve(_gram(J, lam), J).T


def project_kinematic_damped(J: jax.Array, v: jax.Array, lam: float) -> jax.Array:
    """``(I − Jᵀ (J Jᵀ + λ² I)⁻¹ J) v`` (n,) without forming the (n, n) projector."""
    y = la.spd_solve(_gram(J, lam), la.matvec(J, v))  # (m,)
    return v - la.matvec(J.T, y)


def projector_kinematic_damped(J: jax.Array, lam: float) -> jax.Array:
    """``I − Jᵀ (J Jᵀ + λ² I)⁻¹ J`` (n, n); see the module docstring."""
    n = J.shape[1]
    return jnp.eye(n, dtype=J.dtype) - la.matmul(J.T, la.spd_solve(_gram(J, lam), J))


def _task_inverse_inertia(J: jax.Array, M: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(Cholesky factor of M, ``A = J M⁻¹ Jᵀ`` symmetrized)."""
    LM = la.cholesky(0.5 * (M + M.T))
    A = la.matmul(J, la.cho_solve(LM, J.T))
    return LM, 0.5 * (A + A.T)


def _damped_inertia_times(A: jax.Array, y: jax.Array, lam: float) -> jax.Array:
    """``Mx y = (A² + λ² I)⁻¹ A y`` (m,), Mx the damped pseudo-inverse of the SPD A."""
    A2 = la.matmul(A, A)
    A2 = 0.5 * (A2 + A2.T) + jnp.square(lam) * jnp.eye(A.shape[0], dtype=A.dtype)
    return la.spd_solve(A2, la.matvec(A, y))


def damped_task_inertia(J: jax.Array, M: jax.Array, lam: float) -> jax.Array:
    """``Mx = pinv_λ(J M⁻¹ Jᵀ) = (A² + λ² I)⁻¹ A`` (m, m), A = J M⁻¹ Jᵀ [kg | kg m²]."""
    _, A = _task_inverse_inertia(J, M)
    A2 = la.matmul(A, A)
    A2 = 0.5 * (A2 + A2.T) + jnp.square(lam) * jnp.eye(A.shape[0], dtype=A.dtype)
    Mx = la.spd_solve(A2, A)
    return 0.5 * (Mx + Mx.T)


def project_dynamic_damped(J: jax.Array, M: jax.Array, v: jax.Array, lam: float) -> jax.Array:
    """``(I − Jᵀ Mx J M⁻¹) v`` (n,), Mx of :func:`damped_task_inertia`, without forming P."""
    LM, A = _task_inverse_inertia(J, M)
    y = la.matvec(J, la.cho_solve(LM, v))  # J M⁻¹ v (m,)
    return v - la.matvec(J.T, _damped_inertia_times(A, y, lam))


def projector_dynamic_damped(J: jax.Array, M: jax.Array, lam: float) -> jax.Array:
    """``I − Jᵀ Mx J M⁻¹`` (n, n); see the module docstring."""
    n = J.shape[1]
    LM = la.cholesky(0.5 * (M + M.T))
    JMinv = la.cho_solve(LM, J.T).T  # J M⁻¹ (m, n), M symmetric
    return jnp.eye(n, dtype=J.dtype) - la.matmul(
        J.T, la.matmul(damped_task_inertia(J, M, lam), JMinv)
    )
