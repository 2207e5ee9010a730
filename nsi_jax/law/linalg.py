"""Small dense linear algebra (k ≤ ~12) in plain ``jax.numpy``, unrolled over static sizes.

Why not ``jnp.linalg`` / ``jax.scipy.linalg``: on CPU those lower to LAPACK custom calls
(potrf, trsm) that jax runs through a parallel batch map; with a large ``vmap`` batch two
such calls executing concurrently inside one XLA program deadlock the CPU runtime (observed
with jax 0.10.2 at batch 1024: all workers idle, two threads waiting in
``jax::ParallelBatchMap`` from ``lapack_strsm_ffi``; ``--xla_cpu_multi_thread_eigen=false``
does not help). These unrolled versions are elementwise code under ``vmap`` — no custom calls,
no hang — and for 6×6/7×7 matrices they are as fast or faster.

Everything takes one matrix (batch with ``vmap``) and is differentiable by plain autodiff. (The
matrix square root, :func:`nsi_jax.law.sqrtm.spd_sqrtm`, is a Newton–Schulz iteration on
:func:`matmul`: no eigendecomposition is needed anywhere in the hot path.)

Entries and rows are read through one ``lax.split`` per matrix (:func:`_entries`), not by
indexing: reverse mode transposes a split into one concatenate, but each ``A[i, j]`` into a
zero-padded copy of the whole matrix that is then summed (k² of them per Cholesky factor).
Measured at batch 1024 (float32, 7×7, reverse mode, per matrix): ``F⁻¹ K F⁻ᵀ`` from
``F = cholesky(M)`` 38.8 -> 3.3 µs, the whole inertia-aware damping 61 -> 18 µs (with the
square root's own derivative, :mod:`nsi_jax.law.sqrtm`); values agree to rounding (XLA fuses
the two forms differently: the tuning loss moved by 1.8e-7 relative in float32).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _rows(x: jax.Array) -> list[jax.Array]:
    """``[x[0], x[1], ...]`` along the first axis, as one split: its transpose (reverse mode)
    is one concatenate, where k separate slices transpose to k zero-padded full-size arrays
    that are then summed."""
    return [jnp.reshape(r, r.shape[1:]) for r in jax.lax.split(x, [1] * x.shape[0], axis=0)]


def _entries(A: jax.Array) -> list[list[jax.Array]]:
    """``A[i][j]`` of a (k, m) matrix as nested lists of scalars (see :func:`_rows`)."""
    return [_rows(r) for r in _rows(A)]


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for small matrices, a (k, m), b (m, l), as a sum of m outer products.

    Under a large ``vmap``, XLA CPU runs a batched ``dot`` of 7×7 matrices as one small GEMM per
    batch element (about 1.6 µs each at batch 1024, measured); the same product as m fused
    multiply-adds over the batch costs about 0.05 µs. Use this for matrix-matrix products in
    the controller's hot path (matrix-vector products: :func:`matvec`).

    The product is materialized (``lax.optimization_barrier``): otherwise XLA fuses the
    multiply-adds into consumers that read each entry several times (the next product) and
    recomputes the entry at every read — in the Newton–Schulz square root that made each
    iteration's two products redo ``Z Y`` once per entry (k-fold work). Values and derivatives
    are unchanged (the barrier is an identity).
    """
    cols, rows = _rows(a.T), _rows(b)
    out = cols[0][:, None] * rows[0][None, :]
    for j in range(1, a.shape[1]):
        out = out + cols[j][:, None] * rows[j][None, :]
    return jax.lax.optimization_barrier(out)


def cholesky(A: jax.Array) -> jax.Array:
    """Lower-triangular L with ``A = L Lᵀ`` for SPD ``A`` (k, k).

    Written entry by entry (each entry a scalar under ``vmap``, i.e. a batch vector), so the
    whole factorization fuses into elementwise loops: no per-column updates of a (k, k) array.
    """
    k = A.shape[0]
    a = _entries(A)
    L = [[None] * k for _ in range(k)]
    zero = jnp.zeros((), A.dtype)
    for j in range(k):
        d = a[j][j]
        for m in range(j):
            d = d - L[j][m] * L[j][m]
        L[j][j] = jnp.sqrt(d)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, k):
            v = a[i][j]
            for m in range(j):
                v = v - L[i][m] * L[j][m]
            L[i][j] = v * inv
    return jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(k)]) for i in range(k)])


def solve_lower(L: jax.Array, b: jax.Array) -> jax.Array:
    """x with ``L x = b``; L (k, k) lower triangular, b (k,) or (k, m) (row by row)."""
    k = L.shape[0]
    Le, rows = _entries(L), _rows(b)
    x = []
    for i in range(k):
        v = rows[i]
        for j in range(i):
            v = v - Le[i][j] * x[j]
        x.append(v / Le[i][i])
    return jnp.stack(x)


def solve_lower_t(L: jax.Array, b: jax.Array) -> jax.Array:
    """x with ``Lᵀ x = b``; L (k, k) lower triangular, b (k,) or (k, m) (row by row)."""
    k = L.shape[0]
    Le, rows = _entries(L), _rows(b)
    x = [None] * k
    for i in reversed(range(k)):
        v = rows[i]
        for j in range(i + 1, k):
            v = v - Le[j][i] * x[j]
        x[i] = v / Le[i][i]
    return jnp.stack(x)


def cho_solve(L: jax.Array, b: jax.Array) -> jax.Array:
    """x with ``L Lᵀ x = b`` given the Cholesky factor L of :func:`cholesky`."""
    return solve_lower_t(L, solve_lower(L, b))


def spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """x with ``A x = b`` for SPD ``A`` (symmetrized first)."""
    return cho_solve(cholesky(0.5 * (A + A.T)), b)


# Small reductions written out over the static length: under a large ``vmap``, XLA CPU lowers
# a ``reduce`` or a matrix-vector ``dot`` over a handful of entries to its own fused kernel
# with a fixed cost of several µs per call over the whole batch (measured at batch 1024: three
# 7-entry reductions 17 µs per step, the same sums written out 5.5 µs); written out as adds
# they fuse into the surrounding elementwise loop.


def vsum(x: jax.Array) -> jax.Array:
    """``sum(x)`` of a small vector x (k,), written out as k − 1 adds."""
    s = x[0]
    for i in range(1, x.shape[0]):
        s = s + x[i]
    return s


def vall(mask: jax.Array) -> jax.Array:
    """``all(mask)`` of a small boolean vector (k,), written out as k − 1 ``&``."""
    out = mask[0]
    for i in range(1, mask.shape[0]):
        out = out & mask[i]
    return out


def dot(x: jax.Array, y: jax.Array) -> jax.Array:
    """``x · y`` of small vectors (k,), written out as k multiply-adds."""
    s = x[0] * y[0]
    for i in range(1, x.shape[0]):
        s = s + x[i] * y[i]
    return s


def matvec(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a @ x`` for a small matrix a (m, k) and vector x (k,), as k column multiply-adds."""
    out = a[:, 0] * x[0]
    for j in range(1, a.shape[1]):
        out = out + a[:, j] * x[j]
    return out
