"""Null-space bases Z (J Zᵀ = 0) and projectors for a redundant arm.

Everything here is written for ONE unbatched arm; batch with ``jax.vmap``. Shapes use
m = 6 task rows (any m works), n joints and redundancy r = n − m.

Bases ``Z`` have shape ``(r, n)``; their rows span the right null space of the task Jacobian
``J`` ``(m, n)``, i.e. ``J Zᵀ = 0``:

* :func:`basis_cofactor` (r = 1): ``z_i = (−1)^{n+i} det(J_i)`` (1-based i), computed by an
  explicit Laplace expansion (a polynomial in J: exact, smooth, finite gradients everywhere,
  fast at large batch sizes). ``‖z‖ = √det(J Jᵀ)`` (Cauchy–Binet), Yoshikawa's manipulability.
* :func:`basis_partitioned` (any r ≥ 1): ``Z = [−J_rᵀ J_m⁻ᵀ, I_r]`` from one linear solve
  (the seed prints ``J_m⁻¹``; the transpose is required).
* :func:`basis_partitioned_scaled`: ``Z̄ = det(J_m)·Z``, inverse-free (adjugate / Cramer form,
  each row is the cofactor vector of an m×(m+1) sub-Jacobian), finite at singular ``J_m``.
  Both partitioned bases use a FIXED column split (default: the last r columns redundant),
  so they degenerate where that J_m is singular even when J has full rank (an algorithmic
  singularity: on panda_rail, P from the scaled one was 81 % off Khatib's at a posture with
  σ_min(J) = 0.2). Kept as explicit options.
* :func:`basis_max_volume` (any r ≥ 1; the "auto" basis for r ≥ 2): the partitioned basis on
  the split of largest |det J_m| among all C(n, m) (computed from the maximal minors, no
  LAPACK), at a fixed size K = :data:`SCALE_MAX_VOLUME`: entries ≤ K, singular values in
  [K, K√(1 + m r)] at every full-rank J, whatever the column scales. It fades (shrinks to 0)
  only where the chosen minor u is small against the Hadamard bounds of J (products of its
  row norms, and of its column norms): below :data:`FADE_RATIO_MAX_VOLUME` times them;
  above, the fade factor is exactly 1. The split is a pure function of J (no hysteresis: P
  does not depend on it beyond the ε damping, ~1e-12). Some switch is unavoidable: for r = 2,
  n = 8 not even one continuous nonvanishing null vector exists on all full-rank J (it would
  be a section of the circle bundle SO(8) → SO(8)/SO(2), but π₁(SO(8)) = Z/2 has no Z
  factor).
* :func:`basis_orthonormal`: orthonormal rows (QR or SVD of ``Jᵀ``), the test oracle.

Projectors ``(n, n)``:

* :func:`projector_kinematic` ``P₁ = Zᵀ (Z Zᵀ)⁻¹ Z = I − J⁺ J``.
* :func:`projector_dynamic` ``P₃ = M Zᵀ (Z M Zᵀ)⁻¹ Z = I − Jᵀ Λ J M⁻¹`` (seed eq. 6).
* :func:`projector_khatib` ``I − Jᵀ Λ J M⁻¹`` with ``Λ = (J M⁻¹ Jᵀ)⁻¹`` (reference).

Singularity regularization (used by both Z-based projectors). The r×r system is damped by an
absolute amount, without any branch on a determinant::

    G_ε = Z W Zᵀ + ε · (tr(W) / n) · I_r,      P = W Zᵀ G_ε⁻¹ Z,

with W = M (dynamic) or W = I (kinematic). ``ε`` is in the squared units of Z. G_ε is SPD for
every Z (also Z = 0), so P is a rational function of (Z, M) with a denominator bounded away
from zero: finite, with finite derivatives of every order, at exactly singular J. For r = 1
the regularized projector is the exact one times a scalar fade factor::

    P_ε = P · ρ / (ρ + ε),      ρ = (z M zᵀ) / (tr(M)/n)   (~ ‖z‖² = det(J Jᵀ) for cofactors),

so P_ε → 0 smoothly (quadratically in z) as the manipulability goes to zero, and the relative
distance from the exact projector is ε/ρ ≈ ε/w² at a posture of manipulability w (times an
O(1) inertia ratio). Measured in float64 with the default ε over 200 random postures
(M = A Aᵀ + 7 I): Gaussian 6×7 J (median w = 25): median 1.3e-13, max 9e-11; rows scaled to
Panda-like magnitudes (linear ×0.3, median w = 0.7, min 0.03): median 1.8e-10, max 1.3e-7;
orthonormal basis (ρ = O(1)): ≤ 2e-10. For r ≥ 2, in the eigenbasis y_i of Z M Zᵀ
(eigenvalues g_i), P_ε = Σ_i ρ_i/(ρ_i + ε) · M y_iᵀ y_i / g_i with ρ_i = g_i/(tr(M)/n): each
null-space direction fades on its own. With the max-volume basis (σ_min(Z) ≥ K f, f the
fade factor of :func:`basis_max_volume`) ρ_min ≥ κ·K²·f² (κ = λ_min(M)/(tr(M)/n)), so the
relative distance from the exact projector is ≲ ε/(κK²) ≈ 1e-11 wherever f = 1, i.e. wherever
the minor ratio x ≥ 1 (see :data:`FADE_RATIO_MAX_VOLUME`), a bound that no scale of J enters.
Measured in float64 with the defaults, the controller's P₃ τ₀ vs the exact law (orthonormal
basis from an SVD, undamped) at 200 random postures (MuJoCo terms): panda_rail (r = 2,
κ ≥ 0.013) max 4.8e-12, panda_xyrail (r = 3, κ ≥ 0.007) max 9.3e-12 (all 200 postures; the
orthonormal basis with the same ε: 7.5e-9 and 9.5e-9; the earlier absolute fade
u/√(u² + 0.1²) of unit size: 1.6e-7 and 1.4e-7). Along a straight path from a random posture
into a rank-5 J (σ_min(J) → 0, the other singular values fixed) the fade starts (x = 1) at
σ_min(J) ≈ 4.5e-3 (panda_rail) and 8.1e-3 (panda_xyrail), P₃ is still within 5e-8 of exact
at σ_min(J) = 1.4e-4 and 3.7e-4, and reaches half strength at x ≈ 4e-4 and 5e-4 (σ_min(J) ≈
1.7e-6 and 4e-6); float32 adds at most 3e-3 to the distance from exact along the path
(≤ 1e-4 above σ_min(J) = 1.4e-4).
``eps=0`` gives the exact (undamped) formula.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from ..errors import ConfigError
from . import linalg as la

__all__ = [
    "BASIS_KINDS",
    "EPS_PROJECTOR",
    "FADE_RATIO_MAX_VOLUME",
    "SCALE_MAX_VOLUME",
    "basis",
    "basis_cofactor",
    "basis_max_volume",
    "basis_orthonormal",
    "basis_partitioned",
    "basis_partitioned_scaled",
    "dynamically_consistent_inverse",
    "project_dynamic",
    "project_kinematic",
    "projector_dynamic",
    "projector_khatib",
    "projector_kinematic",
    "task_inertia",
]

EPS_PROJECTOR: float = 1e-10
"""Default absolute damping ε of the r×r solve in the Z-based projectors, in the squared units
of Z. For the cofactor basis ‖z‖² = det(J Jᵀ) = w² (squared Yoshikawa manipulability, m⁶ for a
[linear; angular] Jacobian): the null-space projector fades to half strength at w ≈ √ε = 1e-5
(just above the float32 rounding level of the cofactors) and deviates from the exact projector
by about ε/w² (relative): 1e-8 at w = 0.1. Raise it to fade out earlier near singularities."""

FADE_RATIO_MAX_VOLUME: float = 1e-2
"""Default fade ratio a of :func:`basis_max_volume` (the auto basis for r ≥ 2), dimensionless:
Z is exactly :data:`SCALE_MAX_VOLUME` times the unit-scale partitioned basis (no fade at all)
wherever the minor ratio ``x = (u/a)·√(1/h_r² + 1/h_c²)`` is ≥ 1, and shrinks as
``1 − (1 − x²)³`` below; u is the chosen (largest) |maximal minor| and h_r = ∏_i ‖J_i‖ (rows),
h_c² = Σ_S ∏_{j∈S} ‖c_j‖² (columns c_j) are Hadamard bounds of every maximal minor, so
x ≥ 1 when u is at least a of either. u/h_r does not depend on the task units or the arm's
size, u/h_c not on one large column. Over 3000 random postures each (MuJoCo terms) a·x is
≥ 0.0238 (panda_rail, r = 2) and ≥ 0.0416 (panda_xyrail, r = 3) wherever σ_min(J) > 0.1;
x < 1 only at σ_min(J) ≤ 0.028 (22 panda_rail postures; none of the panda_xyrail ones). With
:data:`EPS_PROJECTOR` the projector fades to half strength at x ≈ (ε/(9K²κ))^¼ ≈ 1e-3 (κ ~
0.01: smallest over mean eigenvalue of M; measured 4e-4..5e-4), i.e. u ≈ 4e-6 of the bound:
above the float32 rounding level of the minors (about 1e-7 of it times a small factor), as
the r = 1 cofactor projector fades at w ≈ 1e-5."""

SCALE_MAX_VOLUME: float = 32.0
"""Size K of :func:`basis_max_volume` where it does not fade: ``Z = K·Z_S`` (entries ≤ K,
singular values in [K, K√(1 + m r)]). Projectors do not depend on the size of Z except
through their absolute damping ε (in squared units of Z): with K = 32 (a power of two, so the
scaling is exact in floating point) that damping moves P₃ by at most ε/(K²κ) ≈ 1e-11 relative
at κ ~ 0.01, instead of ε/κ ≈ 1e-8 for the unit-scale Z_S (or an orthonormal basis)."""

BASIS_KINDS: tuple[str, ...] = (
    "auto",
    "cofactor",
    "max_volume",
    "partitioned",
    "partitioned_scaled",
    "orthonormal",
)
"""Kinds accepted by :func:`basis`."""


# ---------------------------------------------------------------------------------------------
# static index tables (Python, computed once per shape)


def _redundancy(J: jax.Array) -> tuple[int, int, int]:
    """Static (m, n, r) of a Jacobian; ConfigError unless J is 2-D with n ≥ m."""
    if J.ndim != 2:
        raise ConfigError(
            f"J must be one unbatched Jacobian of shape (m, n); got shape {J.shape}. "
            "Batch with jax.vmap."
        )
    m, n = J.shape
    if n < m:
        raise ConfigError(f"J of shape {J.shape} has fewer columns than rows: no redundancy.")
    return m, n, n - m


def _inverse_permutation(perm: tuple[int, ...]) -> jax.Array:
    """Static index array ``inv`` with ``x_perm[inv] = x`` for ``x_perm = x[perm]``."""
    inv = [0] * len(perm)
    for i, p in enumerate(perm):
        inv[p] = i
    return jnp.asarray(inv)


def _cofactor_signs(n: int) -> tuple[int, ...]:
    """(−1)^{n+i} for 1-based i = 1..n."""
    return tuple((-1) ** (n + i) for i in range(1, n + 1))


# ---------------------------------------------------------------------------------------------
# cofactor basis (r = 1)


@functools.cache
def _laplace_program(p: int, q: int) -> tuple[tuple[tuple[tuple[int, int, int], ...], ...], ...]:
    """The row-by-row Laplace expansion of a p×q matrix (p ≤ q) written out term by term.

    Level k = 2..p holds, for every k-subset S of the q columns (lexicographic), the minor on
    rows 0..k−1 and columns S as the terms (sign, column S_t, position of S ∖ S_t in level k−1)
    of ``Σ_t (−1)^{k−1+t} A[k−1, S_t] · minor_{k−1}(S ∖ S_t)``.
    """
    cols = range(q)
    prev_pos = {s: i for i, s in enumerate(itertools.combinations(cols, 1))}
    program = []
    for k in range(2, p + 1):
        subsets = list(itertools.combinations(cols, k))
        program.append(
            tuple(
                tuple(((-1) ** (k - 1 + t), s[t], prev_pos[s[:t] + s[t + 1 :]]) for t in range(k))
                for s in subsets
            )
        )
        prev_pos = {s: i for i, s in enumerate(subsets)}
    return tuple(program)


def _maximal_minors(A: jax.Array) -> jax.Array:
    """All p×p minors of a p×q matrix (p ≤ q), one per p-subset of the columns in
    lexicographic order, shape (C(q, p),).

    Explicit row-by-row Laplace expansion (exterior products of the rows), written out term by
    term on the scalar entries: a polynomial in A with Σ_k k·C(q,k) multiplications (434 for
    6×7) that XLA fuses into a few elementwise loops; no gather, no LAPACK call. The entries
    are taken apart with ONE ``lax.split``.
    """
    p, q = A.shape
    if p == 0:
        return jnp.ones((1,), A.dtype)
    parts = jax.lax.split(A.reshape(p * q), [1] * (p * q))
    a = [[parts[k * q + j].reshape(()) for j in range(q)] for k in range(p)]
    minors = a[0]  # 1×1 minors on row 0, subsets {j}
    for k, level in enumerate(_laplace_program(p, q), start=2):
        row = a[k - 1]
        new = []
        for terms in level:
            (sign, col, pos), *rest = terms
            acc = row[col] * minors[pos] if sign > 0 else -(row[col] * minors[pos])
            for sign, col, pos in rest:
                acc = acc + row[col] * minors[pos] if sign > 0 else acc - row[col] * minors[pos]
            new.append(acc)
        minors = new
    return jnp.stack(minors)


@functools.cache
def _minors_jacobian_tables(
    m: int,
) -> tuple[tuple[tuple[int, ...], ...], np.ndarray, np.ndarray]:
    """Static tables of ∂d_i/∂A_kj for the m×(m+1) minors d_i = det(A without column i).

    ∂d_i/∂A_kj = (−1)^{k+pos} · det(A without row k, without columns i and j) for j ≠ i
    (pos: the position of column j in A_i), 0 for j = i. Returns (rows kept per k, flat
    indices into the (m, C(m+1, m−1)) table of (m−1)-minors, signs), each of shape
    (m+1, m, m+1) for the last two.
    """
    n = m + 1
    rows = tuple(tuple(r for r in range(m) if r != k) for k in range(m))
    lex = {s: i for i, s in enumerate(itertools.combinations(range(n), m - 1))}
    width = len(lex)
    idx = [[[0] * n for _ in range(m)] for _ in range(n)]
    sign = [[[0] * n for _ in range(m)] for _ in range(n)]
    for i in range(n):
        for k in range(m):
            for j in range(n):
                if j == i:
                    continue
                rest = tuple(c for c in range(n) if c not in (i, j))
                pos = j if j < i else j - 1
                idx[i][k][j] = k * width + lex[rest]
                sign[i][k][j] = (-1) ** (k + pos)
    return rows, np.asarray(idx), np.asarray(sign)


@jax.custom_jvp
def _minors_expansion(A: jax.Array) -> jax.Array:
    """All m×m minors of an m×(m+1) matrix, ``d_i = det(A without column i)``, shape (m+1,).

    :func:`_maximal_minors` (a polynomial: exact, finite derivatives everywhere) with a
    custom JVP ``dd_i = Σ_kj (∂d_i/∂A_kj) dA_kj`` whose coefficients, the (m−1)×(m−1)
    minors, come from the same expansion applied to A without each row: the tangent is a
    small contraction, linear in dA, so reverse mode transposes only that contraction (not
    the 434-term expansion), which keeps derivative graphs small and quick to compile.
    """
    # level m lists the m-subsets lexicographically: subset s omits column m − s.
    return _maximal_minors(A)[::-1]


@_minors_expansion.defjvp
def _minors_expansion_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    m = A.shape[0]
    rows, idx, sign = _minors_jacobian_tables(m)
    if m == 1:
        sub_minors = jnp.ones((1, 1), A.dtype)
    else:
        sub_minors = jax.vmap(_maximal_minors)(A[jnp.asarray(rows)])  # (m, C(m+1, m−1))
    D = jnp.asarray(sign, A.dtype) * sub_minors.reshape(-1)[jnp.asarray(idx)]  # (m+1, m, m+1)
    return _minors_expansion(A), jnp.einsum("ikj,kj->i", D, dA)


def basis_cofactor(J: jax.Array) -> jax.Array:
    """Cofactor null-space basis for one redundant degree of freedom (the source's Z basis 1).

    ``z_i = (−1)^{n+i} det(J_i)``, i = 1..n (1-based), J_i = J without column i. Then
    ``det([J; w]) = w·z`` for every row w, hence ``J zᵀ = 0``, and ``‖z‖² = det(J Jᵀ)``
    (Cauchy–Binet): z shrinks to 0 at a kinematic singularity.

    Computed by an explicit Laplace expansion written out on the scalar entries, a polynomial
    in J (finite derivatives of every order everywhere, including singular J) and the fastest
    of the implementations ``python -m nsi_jax.benchmarks.nullspace`` compares at batch 1024,
    forward and reverse (the others: :mod:`nsi_jax.benchmarks.cofactors`).

    Args:
      J: task Jacobian, shape (m, m+1) (m = 6: (6, 7)). Any units; z has units of the
        product of one entry per row (m³ for a [linear m/rad; angular 1/rad] Jacobian).

    Returns:
      Z of shape (1, n).

    Raises:
      ConfigError: if r = n − m ≠ 1 (static shapes).
    """
    _, n, r = _redundancy(J)
    if r != 1:
        raise ConfigError(
            f"basis_cofactor needs exactly one redundant joint (J of shape (m, m+1)); got J of "
            f"shape {J.shape} (r = {r}). Use basis_partitioned_scaled or basis(J, 'auto')."
        )
    d = _minors_expansion(J)
    return (jnp.asarray(_cofactor_signs(n), J.dtype) * d)[None, :]


# ---------------------------------------------------------------------------------------------
# partitioned bases (any r)


def _split_columns(
    n: int, r: int, cols: tuple[int, ...] | None
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Static (main columns, redundant columns) with the redundant ones ``cols`` (default the
    last r). ConfigError on a bad selection."""
    if cols is None:
        cols = tuple(range(n - r, n))
    try:
        cols = tuple(int(c) for c in cols)
    except TypeError as exc:
        raise ConfigError(f"cols must be a static tuple of ints, got {cols!r}") from exc
    cols = tuple(c % n if -n <= c < n else c for c in cols)
    if len(cols) != r or len(set(cols)) != r or any(not 0 <= c < n for c in cols):
        raise ConfigError(
            f"cols must be {r} distinct column indices in [0, {n}) (the redundant joints); "
            f"got {cols!r}"
        )
    main = tuple(c for c in range(n) if c not in cols)
    return main, cols


def basis_partitioned(J: jax.Array, cols: tuple[int, ...] | None = None) -> jax.Array:
    """Partitioned null-space basis ``Z = [−J_rᵀ J_m⁻ᵀ, I_r]`` in the original column order.

    With the static column split ``J = [J_m J_r]`` (J_m: the m "main" columns, J_r: the r
    redundant columns ``cols``), ``J Zᵀ = J_m (−J_m⁻¹ J_r) + J_r = 0``. Computed with one linear
    solve ``X = J_m⁻¹ J_r`` (LU), Z_main = −Xᵀ. The seed's ``J_m⁻¹`` in place of ``J_m⁻ᵀ`` is a
    typo of the source document. The choice of ``cols`` is discrete: keep it fixed per robot so
    it does not switch inside a rollout, and pick it so that J_m stays invertible over the
    workspace; Z blows up where J_m is singular (use :func:`basis_partitioned_scaled` there).

    Args:
      J: task Jacobian, shape (m, n), n ≥ m.
      cols: static tuple of the r = n − m redundant column indices (default: the last r).

    Returns:
      Z of shape (r, n) (dimensionless ratios of Jacobian entries); (0, n) when r = 0.
    """
    _, n, r = _redundancy(J)
    if r == 0:
        return jnp.zeros((0, n), J.dtype)
    main, cols = _split_columns(n, r, cols)
    J_m = J[:, jnp.asarray(main)]
    J_r = J[:, jnp.asarray(cols)]
    X = jnp.linalg.solve(J_m, J_r)  # (m, r) = J_m⁻¹ J_r
    Z_perm = jnp.concatenate([-X.T, jnp.eye(r, dtype=J.dtype)], axis=1)  # columns (main, cols)
    return Z_perm[:, _inverse_permutation(main + cols)]


def basis_partitioned_scaled(J: jax.Array, cols: tuple[int, ...] | None = None) -> jax.Array:
    """Inverse-free partitioned basis ``Z̄ = det(J_m)·Z = [−J_rᵀ adj(J_m)ᵀ, det(J_m) I_r]``.

    By Cramer's rule row k of Z̄ is the cofactor vector (as in :func:`basis_cofactor`) of the
    m×(m+1) sub-Jacobian ``[J_m, J[:, cols[k]]]``, placed back in the original columns; each
    is computed by the polynomial Laplace expansion, so Z̄ is a polynomial in J: finite, with
    finite derivatives, also where J_m (or J) is singular (there Z̄ shrinks to 0). For r = 1
    and the default ``cols`` it equals :func:`basis_cofactor`.

    Args:
      J: task Jacobian, shape (m, n), n ≥ m.
      cols: static tuple of the r redundant column indices (default: the last r).

    Returns:
      Z̄ of shape (r, n) (units of det(J_m)); (0, n) when r = 0.
    """
    m, n, r = _redundancy(J)
    if r == 0:
        return jnp.zeros((0, n), J.dtype)
    main, cols = _split_columns(n, r, cols)
    idx = jnp.asarray([(*main, c) for c in cols])  # (r, m+1)
    subs = jnp.transpose(J[:, idx], (1, 0, 2))  # (r, m, m+1)
    signs = jnp.asarray(_cofactor_signs(m + 1), J.dtype)
    cof = signs * jax.vmap(_minors_expansion)(subs)  # (r, m+1)
    # row k: main columns get cof[k, :m], column cols[k] gets det(J_m) = cof[k, m]
    Z_perm = jnp.concatenate([cof[:, :m], cof[:, m:] * jnp.eye(r, dtype=J.dtype)], axis=1)
    return Z_perm[:, _inverse_permutation(main + cols)]


@functools.cache
def _max_volume_tables(m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Static tables of the scaled partitioned bases of all C(n, m) column splits.

    Split k (the k-th m-subset S of the columns, lexicographic as :func:`_maximal_minors`;
    redundant columns R = the rest, ascending): row i of ``Z̄ = det(J_S)·[−(J_S⁻¹ J_R)ᵀ, I_r]``
    is the signed cofactor vector ``c`` (m+1,) of the sub-Jacobian ``J[:, (*S, R_i)]``
    (Cramer's rule, as in :func:`basis_partitioned_scaled`), placed back in the original
    columns: ``Z̄[i, S_p] = c[p]``, ``Z̄[i, R_i] = c[m] = det(J_S)``, 0 at the other redundant
    columns.

    Returns:
      (sub-Jacobian columns (C, r, m+1), placement (C, r, n): index into c extended by one
      trailing zero), C = C(n, m).
    """
    r = n - m
    subsets = list(itertools.combinations(range(n), m))
    columns = np.zeros((len(subsets), r, m + 1), dtype=np.int32)
    place = np.full((len(subsets), r, n), m + 1, dtype=np.int32)
    for k, S in enumerate(subsets):
        R = tuple(c for c in range(n) if c not in S)
        for i, c in enumerate(R):
            columns[k, i] = (*S, c)
            place[k, i, list(S)] = range(m)
            place[k, i, c] = m
    return columns, place


def _elementary_symmetric(v: jax.Array, k: int) -> jax.Array:
    """e_k(v₁, …, v_n) = Σ over k-subsets S of ∏_{j∈S} v_j (a polynomial: n·k multiply-adds)."""
    e = [jnp.ones((), v.dtype)] + [jnp.zeros((), v.dtype)] * k
    for j in range(v.shape[0]):
        for i in range(min(k, j + 1), 0, -1):
            e[i] = e[i] + v[j] * e[i - 1]
    return e[k]


def _power_of_two_scale(J: jax.Array) -> jax.Array:
    """2^e with max|J| = f·2^e, f ∈ [0.5, 1) (1 for J = 0), outside any derivative."""
    amax = jax.lax.stop_gradient(jnp.max(jnp.abs(J)))
    _, e = jnp.frexp(amax)
    return jnp.where(amax > 0, jnp.ldexp(jnp.ones((), J.dtype), e), jnp.ones((), J.dtype))


def _max_volume_fade(d: jax.Array, J: jax.Array, ratio: float) -> jax.Array:
    """Scalar c with ``Z = c·Z̄_S`` (``Z̄_S = d·Z_S``): ``c = f(x)/d``.

    Two Hadamard bounds hold for EVERY maximal minor: ``d² ≤ h_r² = ∏_i ‖J_i‖²`` (rows i) and
    ``d² ≤ h_c² = e_m(‖c_1‖², …, ‖c_n‖²)`` (columns c_j; e_m = Σ_S ∏_{j∈S} ‖c_j‖²). With
    ``y = x² = d²·(1/h_r² + 1/h_c²)/a²`` (a = ratio) the minor counts as not small when it is
    not small against either: h_r is blind to the row scales (task units, arm size), h_c to a
    single large column. ``f = 1`` for y ≥ 1 (c = 1/d: Z̄_S·c is exactly Z_S) and
    ``f = 1 − (1 − y)³`` below (C² at y = 1, ≈ 3y near 0), i.e. for y < 1
    ``c = d·(3 − 3y + y²)·(1/h_r² + 1/h_c²)/a²``: finite, with finite derivatives, at every J.
    J is expected with its largest entry near 1 (:func:`basis_max_volume` scales it so). A
    bound below √(smallest normal number) (1e-19 in float32: a row of J below ~1e-9 of its
    largest entry, zero at that precision) counts as 0 and its term is dropped, so that
    1/h² and its derivative −1/h⁴ stay finite (no 0·∞); the 1/d branch only sees a safe
    denominator.
    """
    m = J.shape[0]
    tiny = jnp.sqrt(jnp.finfo(J.dtype).tiny)
    h_r2 = jnp.prod(jnp.sum(J * J, axis=1))
    h_c2 = _elementary_symmetric(jnp.sum(J * J, axis=0), m)
    w = sum(jnp.where(h2 > tiny, 1 / jnp.where(h2 > tiny, h2, 1), 0) for h2 in (h_r2, h_c2))
    w = w / jnp.asarray(ratio * ratio, J.dtype)
    y = d * d * w
    full = y >= 1
    d_safe = jnp.where(full, d, jnp.ones_like(d))
    return jnp.where(full, 1 / d_safe, d * (3 - 3 * y + y * y) * w)


def basis_max_volume(J: jax.Array, fade_ratio: float = FADE_RATIO_MAX_VOLUME) -> jax.Array:
    """Partitioned basis on the column split of largest |det J_m|, scale-free (the "auto"
    basis for r ≥ 2).

    All C(n, m) maximal minors ``d_S = det(J[:, S])`` come from one polynomial Laplace
    expansion (no LAPACK call; values only: the choice is piecewise constant, so no
    derivative is traced through it). The split with the largest ``u = |d_S|`` is used: by
    Cramer's rule every entry of ``X = J_S⁻¹ J_R`` is a ratio of two maximal minors, so
    ``|X_ij| ≤ 1`` (maximal-volume property) and ``Z_S = [−Xᵀ, I_r]`` (original column order)
    has singular values in ``[1, √(1 + m r)]`` for EVERY full-rank J, whatever the column
    scales: unlike a fixed split (:func:`basis_partitioned`, :func:`basis_partitioned_scaled`),
    it has no algorithmic singularities. J has full rank iff some maximal minor is nonzero
    (Cauchy–Binet: ``Σ_S d_S² = det(J Jᵀ)``), so u > 0 exactly where J has full rank.

    Computed inverse-free from the scaled basis ``Z̄_S = d_S·Z_S`` (=
    :func:`basis_partitioned_scaled` on that split: r cofactor vectors of m×(m+1)
    sub-Jacobians, whose compact custom derivative is what reverse mode sees) as
    ``Z = K·f(x)·Z_S`` (K = :data:`SCALE_MAX_VOLUME`) with the fade f of the dimensionless
    minor ratio x of u against the Hadamard bounds of J (:data:`FADE_RATIO_MAX_VOLUME`, a =
    ``fade_ratio``: the scale of the other minors): f = 1 EXACTLY wherever x ≥ 1 (there Z is
    K·Z_S itself and the projectors are exact up to their own ε damping), and
    ``f = 1 − (1 − x²)³`` below (C², ≈ 3x² near a kinematic singularity, exactly 0 when all
    minors are 0). Z is finite, with finite derivatives, at every J (singular included): see
    :func:`_max_volume_fade`. Where the row bound decides, scaling the task rows of J (units)
    changes neither the split nor f.

    The split is a pure function of J (argmax, ties to the first split in lexicographic
    order), not hysteretic: it can switch between two steps of a rollout. x depends on u (and
    the bounds, which do not depend on the split), continuous across a switch, and projectors
    do not depend on the basis except through the ε damping, so a switch changes P₃ by at most
    that, ~1e-11 relative at regular postures (module docstring), and derivatives are those of
    the split in use.

    Args:
      J: task Jacobian, shape (m, n), n ≥ m.
      fade_ratio: static a in (0, 1] (default :data:`FADE_RATIO_MAX_VOLUME`): the rows are
        exactly K times the unit-scale basis where the chosen minor is at least a times one
        of the Hadamard bounds of J, and shrink below.

    Returns:
      Z of shape (r, n), dimensionless, ``J Zᵀ = 0``; (0, n) when r = 0.
    """
    m, n, r = _redundancy(J)
    if r == 0:
        return jnp.zeros((0, n), J.dtype)
    if not 0 < fade_ratio <= 1:
        raise ConfigError(
            f"fade_ratio must be in (0, 1] (the chosen minor over the Hadamard bounds); "
            f"got {fade_ratio!r}"
        )
    # Z does not change under J → J/s for any s > 0 (neither Z_S nor x do): divide by the power
    # of two at the largest |entry| (exact in floating point; a constant for the derivative,
    # which is then exact too), so that minors and bounds neither overflow nor underflow
    J = J / _power_of_two_scale(J)
    columns, place = _max_volume_tables(m, n)
    # the split: argmax over all maximal minors, outside any derivative (piecewise constant)
    k = jnp.argmax(jnp.abs(_maximal_minors(jax.lax.stop_gradient(J))))
    subs = jnp.transpose(J[:, jnp.asarray(columns)[k]], (1, 0, 2))  # (r, m, m+1)
    signs = jnp.asarray(_cofactor_signs(m + 1), J.dtype)
    cof = signs * jax.vmap(_minors_expansion)(subs)  # (r, m+1); cof[:, m] = det(J_S)
    cof = jnp.concatenate([cof, jnp.zeros((r, 1), J.dtype)], axis=1)
    Z_bar = jnp.take_along_axis(cof, jnp.asarray(place)[k], axis=1)  # (r, n)
    return Z_bar * (SCALE_MAX_VOLUME * _max_volume_fade(cof[0, m], J, fade_ratio))


def basis_orthonormal(J: jax.Array, method: str = "qr") -> jax.Array:
    """Orthonormal null-space basis (rows orthonormal, ``Z Zᵀ = I_r``): the test oracle.

    Args:
      J: task Jacobian, shape (m, n), n ≥ m, full row rank.
      method: static. ``"qr"`` (default): last r columns of Q in the complete QR of ``Jᵀ``
        (differentiable at full rank). ``"svd"``: last r right singular vectors of J (the most
        robust value near singularities; jax has no derivative for full SVD).

    Returns:
      Z of shape (r, n), dimensionless; (0, n) when r = 0. The sign / rotation within the
      null space is arbitrary (projectors do not depend on it).
    """
    m, n, r = _redundancy(J)
    if r == 0:
        return jnp.zeros((0, n), J.dtype)
    if method == "qr":
        Q, _ = jnp.linalg.qr(J.T, mode="complete")  # (n, n)
        return Q[:, m:].T
    if method == "svd":
        _, _, Vh = jnp.linalg.svd(J, full_matrices=True)
        return Vh[m:]
    raise ConfigError(f"unknown orthonormal method {method!r}; choose 'qr' or 'svd'")


def basis(J: jax.Array, kind: str = "auto") -> jax.Array:
    """Null-space basis of J by kind (static).

    Args:
      J: task Jacobian, shape (m, n), n ≥ m.
      kind: one of :data:`BASIS_KINDS`. ``"auto"``: zeros for r = 0, :func:`basis_cofactor`
        for r = 1, :func:`basis_max_volume` (largest-minor column split, scale-free; no
        algorithmic singularities) for r ≥ 2. ``"cofactor"`` (r = 1 only), ``"max_volume"``,
        ``"partitioned"`` / ``"partitioned_scaled"`` (fixed split: the last r columns
        redundant; singular where that J_m is) or ``"orthonormal"``.

    Returns:
      Z of shape (r, n).
    """
    _, n, r = _redundancy(J)
    if kind == "auto":
        if r == 0:
            return jnp.zeros((0, n), J.dtype)
        return basis_cofactor(J) if r == 1 else basis_max_volume(J)
    if kind == "cofactor":
        return basis_cofactor(J)
    if kind == "max_volume":
        return basis_max_volume(J)
    if kind == "partitioned":
        return basis_partitioned(J)
    if kind == "partitioned_scaled":
        return basis_partitioned_scaled(J)
    if kind == "orthonormal":
        return basis_orthonormal(J)
    raise ConfigError(f"unknown basis kind {kind!r}; choose one of {BASIS_KINDS}")


# ---------------------------------------------------------------------------------------------
# projectors


def _damped_projector(Z: jax.Array, W: jax.Array, eps: float) -> jax.Array:
    """``W Zᵀ (Z W Zᵀ + ε·tr(W)/n·I)⁻¹ Z`` by a Cholesky solve of the r×r system."""
    r, n = Z.shape
    if r == 0:
        return jnp.zeros((n, n), Z.dtype)
    WZt = la.matmul(W, Z.T)  # (n, r)
    G = la.matmul(Z, WZt)
    G = 0.5 * (G + G.T) + (eps * jnp.trace(W) / n) * jnp.eye(r, dtype=Z.dtype)
    return la.matmul(WZt, la.spd_solve(G, Z))


def _damped_project(Z: jax.Array, W: jax.Array, v: jax.Array, eps: float) -> jax.Array:
    """``W Zᵀ (Z W Zᵀ + ε·tr(W)/n·I)⁻¹ Z v`` (n,): :func:`_damped_projector` applied to the
    vector v without forming the (n, n) matrix (O(n r) after ``W Zᵀ`` instead of O(n² r))."""
    r, n = Z.shape
    if r == 0:
        return jnp.zeros((n,), Z.dtype)
    WZt = la.matmul(W, Z.T)  # (n, r)
    G = la.matmul(Z, WZt)
    trace = la.vsum(jnp.diagonal(W))
    G = 0.5 * (G + G.T) + (eps * trace / n) * jnp.eye(r, dtype=Z.dtype)
    y = la.spd_solve(G, la.matvec(Z, v))  # (r,) = G⁻¹ Z v
    return la.matvec(WZt, y)


def project_kinematic(Z: jax.Array, v: jax.Array, eps: float = EPS_PROJECTOR) -> jax.Array:
    """``P₁ v`` (n,) with P₁ of :func:`projector_kinematic`, without forming P₁."""
    n = Z.shape[1]
    return _damped_project(Z, jnp.eye(n, dtype=Z.dtype), v, eps)


def project_dynamic(
    Z: jax.Array, M: jax.Array, v: jax.Array, eps: float = EPS_PROJECTOR
) -> jax.Array:
    """``P₃ v`` (n,) with P₃ of :func:`projector_dynamic`, without forming P₃: for r = 1,
    ``M zᵀ (z·v) / (z M zᵀ + ε tr(M)/n)``. What the controller uses (``τ_null = P₃ τ₀``)."""
    return _damped_project(Z, M, v, eps)


def projector_kinematic(Z: jax.Array, eps: float = EPS_PROJECTOR) -> jax.Array:
    """Kinematic null-space projector ``P₁ = Zᵀ (Z Zᵀ + ε I_r)⁻¹ Z`` (= I − J⁺J for ε = 0).

    Symmetric and idempotent (for ε = 0); not dynamically consistent. See the module docstring
    for the damping ε (absolute, in squared units of Z; 0 = exact).

    Args:
      Z: null-space basis, shape (r, n); r = 0 gives the zero matrix.
      eps: damping ε ≥ 0 (default :data:`EPS_PROJECTOR`; may be traced).

    Returns:
      P₁ of shape (n, n), dimensionless.
    """
    n = Z.shape[1]
    return _damped_projector(Z, jnp.eye(n, dtype=Z.dtype), eps)


def projector_dynamic(Z: jax.Array, M: jax.Array, eps: float = EPS_PROJECTOR) -> jax.Array:
    """Dynamically consistent null-space projector ``P₃ = M Zᵀ (Z M Zᵀ)⁻¹ Z`` (seed eq. 6).

    ``J M⁻¹ P₃ = 0``, ``P₃ Jᵀ = 0``, ``P₃² = P₃``; equals :func:`projector_khatib` and does not
    depend on which basis Z is used. Solves only the r×r system (Cholesky), damped as
    ``Z M Zᵀ + ε·(tr(M)/n)·I_r`` so that P is finite with finite gradients at exactly singular
    J (where the cofactor / scaled bases vanish, P fades to 0; see the module docstring). In
    the controller: ``τ_null = P₃ τ₀``.

    Args:
      Z: null-space basis, shape (r, n); r = 0 gives the zero matrix.
      M: joint-space inertia, SPD, shape (n, n) [kg m², kg].
      eps: damping ε ≥ 0 (default :data:`EPS_PROJECTOR`; may be traced); 0 = exact formula.

    Returns:
      P₃ of shape (n, n), dimensionless (maps joint torques to joint torques).
    """
    return _damped_projector(Z, M, eps)


def projector_khatib(J: jax.Array, M: jax.Array) -> jax.Array:
    """Khatib's dynamically consistent projector ``I − Jᵀ Λ J M⁻¹``, ``Λ = (J M⁻¹ Jᵀ)⁻¹``.

    Reference implementation by two Cholesky solves (no explicit inverse); needs full-rank J.

    Args:
      J: task Jacobian, shape (m, n).
      M: joint-space inertia, SPD, shape (n, n).

    Returns:
      P of shape (n, n); the zero matrix (up to rounding) when n = m.
    """
    n = J.shape[1]
    MinvJt = cho_solve(cho_factor(M), J.T)  # (n, m) = M⁻¹ Jᵀ
    A = J @ MinvJt
    A = 0.5 * (A + A.T)
    # Jᵀ Λ J M⁻¹ = Jᵀ A⁻¹ (M⁻¹ Jᵀ)ᵀ  (M symmetric)
    return jnp.eye(n, dtype=J.dtype) - J.T @ cho_solve(cho_factor(A), MinvJt.T)


def task_inertia(J: jax.Array, M: jax.Array, damping: float = 0.0) -> jax.Array:
    """Task-space inertia ``Λ = (J M⁻¹ Jᵀ + damping² I)⁻¹`` by Cholesky solves.

    Args:
      J: task Jacobian, shape (m, n) [rows: m/rad (linear), 1 (angular)].
      M: joint-space inertia, SPD, shape (n, n).
      damping: damping added as damping² to the diagonal of J M⁻¹ Jᵀ before inversion (units of
        √(J M⁻¹ Jᵀ)); use > 0 to keep Λ finite near singular J. May be traced.

    Returns:
      Λ of shape (m, m), SPD [kg, kg m²].
    """
    m = J.shape[0]
    A = la.matmul(J, la.spd_solve(M, J.T))
    A = 0.5 * (A + A.T) + jnp.square(damping) * jnp.eye(m, dtype=J.dtype)
    Lam = la.spd_solve(A, jnp.eye(m, dtype=J.dtype))
    return 0.5 * (Lam + Lam.T)


def dynamically_consistent_inverse(J: jax.Array, M: jax.Array, Lam: jax.Array) -> jax.Array:
    """Dynamically consistent generalized inverse ``J̄ = M⁻¹ Jᵀ Λ`` (Cholesky solve with M).

    Args:
      J: task Jacobian, shape (m, n).
      M: joint-space inertia, SPD, shape (n, n).
      Lam: task-space inertia Λ, shape (m, m) (from :func:`task_inertia`).

    Returns:
      J̄ of shape (n, m); ``J J̄ = I`` when Λ is undamped.
    """
    return la.matmul(la.spd_solve(M, J.T), Lam)
