"""The cofactor null-space basis (r = 1) computed four other ways, for the benchmark only.

:func:`nsi_jax.law.nullspace.basis_cofactor` computes ``z_i = (−1)^{n+i} det(J_i)`` by an explicit
Laplace expansion written out on the scalar entries (a polynomial in J, finite derivatives
everywhere, the fastest at batch 1024 forward and reverse). ``python -m
nsi_jax.benchmarks.nullspace`` compares it with the variants here, which are not used by the
library:

- ``"expansion_gather"``: the same polynomial vectorized per level with static gathers
  (compiles faster, runs slower);
- ``"minors_det"``: ONE batched ``jnp.linalg.det`` of the stacked (m+1, m, m) minors;
- ``"separate_det"``: m+1 separate ``jnp.delete`` + ``det`` calls (the slow baseline);
- ``"lu_adjugate"``: all cofactors from one LU of ``[J; 0]`` (value exact; not polynomial, so
  derivatives are not guaranteed finite at singular J).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp

from nsi_jax.errors import ConfigError
from nsi_jax.law import nullspace as ns

COFACTOR_METHODS: tuple[str, ...] = (
    "expansion",
    "expansion_gather",
    "minors_det",
    "separate_det",
    "lu_adjugate",
)
"""``"expansion"`` is :func:`nsi_jax.law.nullspace.basis_cofactor`; the others are defined here."""


@functools.cache
def _laplace_tables(m: int) -> tuple[tuple[tuple[int, ...], ...], ...]:
    """Index tables of the row-by-row Laplace expansion of an m×(m+1) matrix.

    Level k (k = 2..m) holds the k×k minors on rows 0..k−1 for every k-subset S of the m+1
    columns (lexicographic). Each is ``Σ_t (−1)^{k−1+t} A[k−1, S_t] · minor_{k−1}(S ∖ S_t)``.
    Returns, per level, (column indices, previous-level indices, signs), each (C(m+1,k), k).
    """
    cols = range(m + 1)
    prev_index = {s: i for i, s in enumerate(itertools.combinations(cols, 1))}
    levels = []
    for k in range(2, m + 1):
        subsets = list(itertools.combinations(cols, k))
        col_idx, prv_idx, signs = [], [], []
        for s in subsets:
            col_idx.append(s)
            prv_idx.append(tuple(prev_index[s[:t] + s[t + 1 :]] for t in range(k)))
            signs.append(tuple((-1) ** (k - 1 + t) for t in range(k)))
        levels.append((tuple(col_idx), tuple(prv_idx), tuple(signs)))
        prev_index = {s: i for i, s in enumerate(subsets)}
    return tuple(levels)


def _minors_expansion_gather(A: jax.Array) -> jax.Array:
    """``d_i = det(A without column i)`` of an m×(m+1) matrix, the Laplace expansion
    vectorized per level with static index gathers (a compact graph)."""
    m = A.shape[0]
    minors = A[0]
    for col_idx, prv_idx, signs in _laplace_tables(m):
        col_idx_a = jnp.asarray(col_idx)
        prv_idx_a = jnp.asarray(prv_idx)
        signs_a = jnp.asarray(signs, dtype=A.dtype)
        row = A[col_idx_a.shape[1] - 1]
        minors = jnp.sum(signs_a * row[col_idx_a] * minors[prv_idx_a], axis=-1)
    return minors[::-1]


def _minors_stacked_det(A: jax.Array) -> jax.Array:
    """The same minors by ONE batched ``jnp.linalg.det`` of the stacked (m+1, m, m) minors
    gathered by a static index array."""
    m = A.shape[0]
    idx = jnp.asarray([[j for j in range(m + 1) if j != i] for i in range(m + 1)])
    minors = jnp.transpose(A[:, idx], (1, 0, 2))  # (m+1, m, m)
    return jnp.linalg.det(minors)


def _minors_separate_det(A: jax.Array) -> jax.Array:
    """The same minors by m+1 separate ``jnp.delete`` + ``jnp.linalg.det`` calls (the slow
    baseline measured at batch 1024)."""
    m = A.shape[0]
    return jnp.stack([jnp.linalg.det(jnp.delete(A, i, axis=1)) for i in range(m + 1)])


def _cofactors_lu_adjugate(A: jax.Array) -> jax.Array:
    """Signed cofactors from ONE LU: ``z = ∂ det([A; w]) / ∂w`` (det is linear in the appended
    row w, so this is the last row of the cofactor matrix, independent of w; jax's det
    derivative is a cofactor solve from one LU that stays exact at rank n−1, as here with
    w = 0)."""
    w0 = jnp.zeros((A.shape[1],), A.dtype)
    return jax.grad(lambda w: jnp.linalg.det(jnp.concatenate([A, w[None, :]], axis=0)))(w0)


_MINORS = {
    "expansion_gather": _minors_expansion_gather,
    "minors_det": _minors_stacked_det,
    "separate_det": _minors_separate_det,
}


def basis_cofactor(J: jax.Array, method: str = "expansion") -> jax.Array:
    """:func:`nsi_jax.law.nullspace.basis_cofactor` by ``method`` (one of
    :data:`COFACTOR_METHODS`); Z of shape (1, n).

    Raises:
      ConfigError: if J is not (m, m+1), or the method is unknown.
    """
    if method == "expansion":
        return ns.basis_cofactor(J)
    if method not in COFACTOR_METHODS:
        raise ConfigError(f"unknown cofactor method {method!r}; choose from {COFACTOR_METHODS}")
    m, n = J.shape[-2:]
    if n != m + 1:
        ns.basis_cofactor(J)  # raises its own error naming the shape
    if method == "lu_adjugate":
        return _cofactors_lu_adjugate(J)[None, :]
    signs = jnp.asarray([(-1) ** (n + i) for i in range(1, n + 1)], J.dtype)
    return (signs * _MINORS[method](J))[None, :]
