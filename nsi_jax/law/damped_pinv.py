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

Mx is applied without squaring A: ``A (A² + λ² I)⁻¹ = Re[(A − iλ I)⁻¹]`` (since
``(A − iλ)⁻¹ = (A + iλ)(A² + λ²)⁻¹``), one complex-symmetric LLᵀ factorization of ``A − iλ I``
(no pivoting needed: its real part A is positive definite). Its condition number is about
cond(A), not cond(A)² as for a solve with ``A² + λ² I``: on the Panda and the iiwa14 at random
postures (cond(A) up to 1e6) float32 stays within 5e-6 of float64 (the squared form: 1e-2).

All functions are pure, for one arm (batch with ``jax.vmap``); J (6, n) [m/rad | 1],
M (n, n) [kg m²], λ in the units of the singular values of J (resp. of A = J M⁻¹ Jᵀ).
The kinematic form solves with ``J Jᵀ + λ² I`` (cond(J)² for small λ; float32 within 4e-5 of
float64 at λ = 0.01 at the same postures).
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


def _shifted_solve(A: jax.Array, b: jax.Array, lam: float) -> jax.Array:
    """``Re[(A − iλ I)⁻¹ b] = A (A² + λ² I)⁻¹ b`` for SPD A (m, m), real b (m,) or (m, k)."""
    cdt = jnp.result_type(A.dtype, jnp.complex64)
    shifted = A.astype(cdt) - (1j * lam) * jnp.eye(A.shape[0], dtype=cdt)
    L = la.cholesky(shifted)  # complex-symmetric L Lᵀ (transpose, no conjugate)
    return jnp.real(la.cho_solve(L, b.astype(cdt)))


def _damped_inertia_times(A: jax.Array, y: jax.Array, lam: float) -> jax.Array:
    """``Mx y = A (A² + λ² I)⁻¹ y`` (m,), Mx the damped pseudo-inverse of the SPD A."""
    return _shifted_solve(A, y, lam)


def damped_task_inertia(J: jax.Array, M: jax.Array, lam: float) -> jax.Array:
    """``Mx = pinv_λ(J M⁻¹ Jᵀ) = A (A² + λ² I)⁻¹`` (m, m), A = J M⁻¹ Jᵀ [kg | kg m²]."""
    _, A = _task_inverse_inertia(J, M)
    Mx = _shifted_solve(A, jnp.eye(A.shape[0], dtype=A.dtype), lam)
    return 0.5 * (Mx + Mx.T)


def project_dynamic_damped(J: jax.Array, M: jax.Array, v: jax.Array, lam: float) -> jax.Array:
    """``(I − Jᵀ Mx J M⁻¹) v`` (n,), Mx of :func:`damped_task_inertia`, without forming P."""
    LM, A = _task_inverse_inertia(J, M)
    y = la.matvec(J, la.cho_solve(LM, v))  # J M⁻¹ v (m,)
    return v - la.matvec(J.T, _damped_inertia_times(A, y, lam))


def projector_dynamic_damped(J: jax.Array, M: jax.Array, lam: float) -> jax.Array:
    """``I − Jᵀ Mx J M⁻¹`` (n, n); see the module docstring."""
    n = J.shape[1]
    LM, A = _task_inverse_inertia(J, M)
    JMinv = la.cho_solve(LM, J.T).T  # J M⁻¹ (m, n), M symmetric
    return jnp.eye(n, dtype=J.dtype) - la.matmul(J.T, _shifted_solve(A, JMinv, lam))
