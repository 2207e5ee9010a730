"""Damping design (nsi_jax.law.damping; finite values and gradients with repeated
eigenvalues). Everything in float64 (autouse x64 fixture); tolerances are stated inline.
References are numpy: the generalized eigenproblem K v = λ Λ v through L = chol(Λ) and the
eigendecomposition of L⁻¹ K L⁻ᵀ (Q = L V, so Λ = Q Qᵀ and K = Q diag(k₀) Qᵀ).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nsi_jax.law import damping as dmp
from nsi_jax.law import linalg as la
from nsi_jax.law import sqrtm


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


# Everything is called through jit: nsi_jax's small linear algebra is unrolled Python code, so
# eager evaluation would dispatch thousands of tiny ops per call (one compile per shape here).
spd_sqrtm = jax.jit(dmp.spd_sqrtm)
inertia_damping = jax.jit(dmp.inertia_damping)
inertia_damping_from_inverse = jax.jit(dmp.inertia_damping_from_inverse)
unit_mass_damping = jax.jit(dmp.unit_mass_damping)
task_inverse_inertia = jax.jit(dmp.task_inverse_inertia)


def _f_sym(S):
    """The function of an unconstrained matrix S that spd_sqrtm represents: sqrtm(S + Sᵀ).
    (spd_sqrtm symmetrizes its input, so only symmetric perturbations are meaningful.)"""
    return spd_sqrtm(S + S.T)


f_sym = jax.jit(_f_sym)
f_sym_jacs = jax.jit(lambda S: (jax.jacfwd(_f_sym)(S), jax.jacrev(_f_sym)(S)))
null_jacs = jax.jit(
    lambda *a: (
        jax.jacfwd(dmp.inertia_damping, argnums=(0, 1, 2))(*a),
        jax.jacrev(dmp.inertia_damping, argnums=(0, 1, 2))(*a),
    )
)


@jax.jit
def task_path(S, J, M):
    """Task-space damping as the controller forms it: from A = J M⁻¹ Jᵀ, K = S + Sᵀ."""
    return inertia_damping_from_inverse(S + S.T, task_inverse_inertia(J, M), 1.0)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def random_spd(k: int, seed: int, scale: float = 1.0) -> np.ndarray:
    """A Aᵀ/k + 0.2 I: eigenvalues ~0.2..4 (cond ≲ 30), times scale."""
    A = np.random.default_rng(seed).standard_normal((k, k))
    return scale * (A @ A.T / k + 0.2 * np.eye(k))


def modal(K: np.ndarray, inertia: np.ndarray):
    """(Q, k₀) with inertia = Q Qᵀ and K = Q diag(k₀) Qᵀ (numpy)."""
    L = np.linalg.cholesky(inertia)
    Li = np.linalg.inv(L)
    k0, V = np.linalg.eigh(Li @ K @ Li.T)
    return L @ V, k0


def modal_damping(K, inertia, zeta: float) -> np.ndarray:
    Q, k0 = modal(K, inertia)
    return Q @ np.diag(2.0 * zeta * np.sqrt(k0)) @ Q.T


# ---- spd_sqrtm ---------------------------------------------------------------------------------

REPEATED = {
    "generic": random_spd(4, seed=1, scale=3.0),
    "3I": 3.0 * np.eye(3),
    "diag(2,2,5)": np.diag([2.0, 2.0, 5.0]),
}


@pytest.mark.parametrize("k", [3, 6, 7])
def test_spd_sqrtm_squares_back(k):
    for seed in range(5):
        A = random_spd(k, seed=10 * k + seed, scale=100.0)
        X = np.asarray(spd_sqrtm(jnp.asarray(A)))
        # float64 eigh: X X reproduces A to ~1e-15·cond(A)^(1/2); 1e-10 relative is loose.
        assert rel(X @ X, A) < 1e-10
        np.testing.assert_allclose(X, X.T, rtol=0, atol=1e-12 * np.abs(X).max())
        assert np.linalg.eigvalsh(X).min() > 0  # the principal (SPD) root


@pytest.mark.parametrize("name", list(REPEATED))
def test_spd_sqrtm_gradients(name):
    A = REPEATED[name]
    S = jnp.asarray(A / 2.0)  # S + Sᵀ = A
    # the matrix square root is analytic on SPD matrices (also with repeated eigenvalues),
    # so central differences with eps = 1e-6 have error ~eps² ≈ 1e-12 plus rounding
    # ~1e-16/eps ≈ 1e-10; atol = rtol = 1e-7 is loose but would catch a wrong derivative.
    check_grads(f_sym, (S,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-7, rtol=1e-7)
    # the derivative satisfies the Sylvester equation X dX + dX X = dA (the derivative of the
    # converged iteration; independent of eigenvectors)
    rng = np.random.default_rng(3)
    dS = rng.standard_normal(A.shape)
    X, dX = jax.jvp(f_sym, (S,), (jnp.asarray(dS),))
    X, dX = np.asarray(X), np.asarray(dX)
    dA = dS + dS.T
    assert np.all(np.isfinite(dX))
    assert rel(X @ dX + dX @ X, dA) < 1e-12  # float64 rounding of a few 3x3 products
    # reverse mode: full Jacobian finite and equal to forward mode (1e-12, same linear map)
    jf, jr = (np.asarray(x) for x in f_sym_jacs(S))
    assert np.all(np.isfinite(jf)) and np.all(np.isfinite(jr))
    np.testing.assert_allclose(jf, jr, rtol=0, atol=1e-12 * np.abs(jf).max())


def test_spd_sqrtm_repeated_exact_values():
    # sqrtm(3I) = √3 I and sqrtm(diag(2,2,5)) = diag(√2,√2,√5), to float64 rounding (1e-14).
    np.testing.assert_allclose(
        spd_sqrtm(jnp.asarray(REPEATED["3I"])), np.sqrt(3) * np.eye(3), rtol=0, atol=1e-14
    )
    np.testing.assert_allclose(
        spd_sqrtm(jnp.asarray(REPEATED["diag(2,2,5)"])),
        np.diag(np.sqrt([2.0, 2.0, 5.0])),
        rtol=0,
        atol=1e-14,
    )


def _spd_with_spread(k: int, spread: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, sqrtm(A)) with eigenvalues log-spaced over [1/spread, 1] and random eigenvectors."""
    Q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((k, k)))
    w = np.logspace(0.0, -np.log10(spread), k)
    return (Q * w) @ Q.T, (Q * np.sqrt(w)) @ Q.T


@pytest.mark.parametrize("spread", [1.0, 1e2, 1e4, 1e6, 1e8])
def test_spd_sqrtm_eigenvalue_spread_float64(spread):
    # the scaled Newton-Schulz iteration is designed for spreads up to SQRTM_SPREAD (1e8 in
    # float64); measured errors ~2e-14 at 1e6. 1e-11 of max|X| leaves room for 1e8 (the smallest
    # eigenvalue, 1e-8, is resolved to ~1e-16/1e-8 relative in A, ~1e-12 in X).
    for k in (6, 7):
        A, X_ref = _spd_with_spread(k, spread, seed=k)
        assert rel(spd_sqrtm(jnp.asarray(A)), X_ref) < 1e-11


@pytest.mark.parametrize("spread", [1.0, 1e3, 1e6])
def test_spd_sqrtm_eigenvalue_spread_float32(spread):
    # float32, spreads up to 1e6: float32 rounding of A (6e-8 of max|A|) limits X to ~1e-6 of
    # max|X| for the softest mode; tolerance 2e-5 of max|X|.
    with jax.enable_x64(False):
        for k in (6, 7):
            A, X_ref = _spd_with_spread(k, spread, seed=k)
            X = dmp.spd_sqrtm(jnp.asarray(A, jnp.float32))
            assert X.dtype == jnp.float32
            assert rel(X, X_ref) < 2e-5


def test_spd_sqrtm_beyond_design_spread_and_singular():
    # wider than designed (1e12) or exactly singular (PSD): finite values and finite
    # gradients, still symmetric; the largest roots stay accurate (1e-9 relative)
    A, X_ref = _spd_with_spread(7, 1e12, seed=3)
    X = np.asarray(spd_sqrtm(jnp.asarray(A)))
    assert np.all(np.isfinite(X)) and rel(X, X.T) < 1e-14
    assert rel(X, X_ref) < 1e-5  # only the softest modes are off, by at most ~1e-6 absolute
    P = np.diag([1.0, 1.0, 0.0])  # rank 2: sqrt(0) = 0
    np.testing.assert_allclose(spd_sqrtm(jnp.asarray(P)), P, rtol=0, atol=1e-14)
    jf, jr = (np.asarray(x) for x in f_sym_jacs(jnp.asarray(P / 2.0)))
    assert np.all(np.isfinite(jf)) and np.all(np.isfinite(jr))


def _frechet_reference(A: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Daleckii–Krein (numpy eigh): the X with S X + X S = sym(G), S = sqrtm(A) SPD."""
    lam, Q = np.linalg.eigh(A)
    s = np.sqrt(lam)
    Gs = 0.5 * (G + G.T)
    return Q @ ((Q.T @ Gs @ Q) / (s[:, None] + s[None, :])) @ Q.T


spd_sqrtm_vjp = jax.jit(lambda A, G: jax.vjp(dmp.spd_sqrtm, A)[1](G)[0])
# reverse-mode autodiff through the iteration itself (how the vjp was computed before)
iteration_vjp = jax.jit(lambda A, G: jax.vjp(lambda A: sqrtm._iterate(0.5 * (A + A.T)), A)[1](G)[0])


@pytest.mark.parametrize("k", [3, 6, 7])
def test_spd_sqrtm_reverse_mode_is_the_frechet_derivative(k):
    # the vjp is the forward-mode map applied to the cotangent (self-adjoint at symmetric A):
    # equal to the eigendecomposition formula and to autodiff through the iteration, float64,
    # 1e-10 relative (the iteration converges to ~1e-15; cond(A) <= 30 here)
    rng = np.random.default_rng(k)
    for seed in range(3):
        A = random_spd(k, seed=100 + 10 * k + seed, scale=5.0)
        G = rng.standard_normal((k, k))
        ct = np.asarray(spd_sqrtm_vjp(jnp.asarray(A), jnp.asarray(G)))
        assert rel(ct, _frechet_reference(A, G)) < 1e-10
        assert rel(ct, iteration_vjp(jnp.asarray(A), jnp.asarray(G))) < 1e-10
        np.testing.assert_allclose(ct, ct.T, rtol=0, atol=1e-14 * np.abs(ct).max())


def test_spd_sqrtm_derivative_batching():
    # the derivative's batching rule: directions at one A (A unbatched, as under jacfwd),
    # a batch of A with their own directions, and a batch of A with one direction all give
    # the per-item jvp / vjp (1e-10 absolute on entries of order 1: the same arithmetic, fused
    # differently under each batching; 1.4e-12 observed)
    rng = np.random.default_rng(5)
    As = jnp.asarray(np.stack([random_spd(4, seed=s) for s in range(3)]))
    Es = jnp.asarray(rng.standard_normal((3, 4, 4)))
    jvp = jax.jit(lambda A, E: jax.jvp(dmp.spd_sqrtm, (A,), (E,))[1])
    one = [[np.asarray(jvp(As[i], Es[j])) for j in range(3)] for i in range(3)]
    cases = {
        "directions at one A": (
            jax.vmap(jvp, in_axes=(None, 0))(As[0], Es),
            [one[0][j] for j in range(3)],
        ),
        "batch of A and E": (jax.vmap(jvp)(As, Es), [one[i][i] for i in range(3)]),
        "batch of A, one E": (
            jax.vmap(jvp, in_axes=(0, None))(As, Es[1]),
            [one[i][1] for i in range(3)],
        ),
    }
    for name, (got, want) in cases.items():
        np.testing.assert_allclose(got, np.stack(want), rtol=0, atol=1e-10, err_msg=name)
    vjps = jax.jit(jax.vmap(lambda A, G: jax.vjp(dmp.spd_sqrtm, A)[1](G)[0], in_axes=(None, 0)))
    got = vjps(As[0], Es)
    for j in range(3):
        want = spd_sqrtm_vjp(As[0], Es[j])
        np.testing.assert_allclose(got[j], want, rtol=0, atol=1e-10, err_msg="vjp directions")


def test_spd_sqrtm_second_order():
    # forward over reverse (a Hessian-vector product) goes through the derivative's own jvp
    # rule: equal to central differences of the gradient, eps 1e-5 (error ~eps² + 1e-16/eps
    # ≈ 1e-10 relative); 1e-6 is loose
    A = jnp.asarray(random_spd(4, seed=8, scale=2.0))
    rng = np.random.default_rng(8)
    W, V = (jnp.asarray(rng.standard_normal((4, 4))) for _ in range(2))
    grad = jax.jit(jax.grad(lambda A: jnp.sum(W * dmp.spd_sqrtm(A))))
    hvp = jax.jit(lambda A, V: jax.jvp(grad, (A,), (V,))[1])(A, V)
    eps = 1e-5
    fd = (grad(A + eps * V) - grad(A - eps * V)) / (2 * eps)
    assert np.all(np.isfinite(np.asarray(hvp)))
    assert rel(hvp, fd) < 1e-6


def test_small_linear_algebra_matches_numpy():
    # la.matmul / cholesky / triangular solves vs numpy, float64 rounding (1e-13 relative)
    rng = np.random.default_rng(7)
    a, b = rng.standard_normal((6, 7)), rng.standard_normal((7, 5))
    assert rel(jax.jit(la.matmul)(a, b), a @ b) < 1e-13
    A = random_spd(7, seed=8)
    L = np.asarray(jax.jit(la.cholesky)(jnp.asarray(A)))
    assert rel(L, np.linalg.cholesky(A)) < 1e-13
    B = rng.standard_normal((7, 3))
    assert rel(jax.jit(la.solve_lower)(L, B), np.linalg.solve(L, B)) < 1e-13
    assert rel(jax.jit(la.solve_lower_t)(L, B[:, 0]), np.linalg.solve(L.T, B[:, 0])) < 1e-13
    assert rel(jax.jit(la.spd_solve)(A, B), np.linalg.solve(A, B)) < 1e-12


# ---- inertia-aware damping ---------------------------------------------------------------------


@pytest.mark.parametrize("k", [6, 7])
@pytest.mark.parametrize("zeta", [1.0, 0.7])
def test_inertia_damping_is_modal(k, zeta):
    for seed in range(4):
        K = random_spd(k, seed=seed, scale=300.0)  # stiffness [N/m]
        Lam = random_spd(k, seed=100 + seed, scale=2.0)  # inertia [kg]
        D = np.asarray(inertia_damping(jnp.asarray(K), jnp.asarray(Lam), zeta))
        # equals Q diag(2ξ√k₀) Qᵀ of the numpy generalized eigenproblem: float64 solves with
        # cond(Λ), cond(K) ≲ 1e2, 1e-10 relative.
        assert rel(D, modal_damping(K, Lam, zeta)) < 1e-10
        # decoupled modes are damped with ratio ξ: in modal coordinates (Q⁻¹ · Q⁻ᵀ) the
        # inertia is I, the stiffness diag(k₀) and the damping exactly diag(2ξ√k₀) (1e-10).
        Q, k0 = modal(K, Lam)
        Qi = np.linalg.inv(Q)
        assert rel(Qi @ Lam @ Qi.T, np.eye(k)) < 1e-10
        assert rel(Qi @ K @ Qi.T, np.diag(k0)) < 1e-10
        assert rel(Qi @ D @ Qi.T, np.diag(2.0 * zeta * np.sqrt(k0))) < 1e-10
        np.testing.assert_allclose(D, D.T, rtol=0, atol=1e-12 * np.abs(D).max())


def test_inertia_damping_unit_inertia_is_2_sqrtm():
    # Λ = I: D = 2ξ sqrtm(K); for diagonal K this is the unit-mass rule diag(2ξ√k).
    K = np.diag([400.0, 300.0, 200.0, 30.0, 20.0, 10.0])
    D = inertia_damping(jnp.asarray(K), jnp.eye(6), 0.5)
    np.testing.assert_allclose(D, np.diag(np.sqrt(np.diag(K))), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_inertia_damping_from_inverse(seed):
    K = random_spd(6, seed=seed, scale=300.0)
    Lam = random_spd(6, seed=50 + seed, scale=2.0)
    zeta = np.array([0.6, 0.8, 1.0, 1.2, 0.9, 0.7])
    a = np.asarray(
        inertia_damping_from_inverse(jnp.asarray(K), jnp.asarray(np.linalg.inv(Lam)), zeta)
    )
    b = np.asarray(inertia_damping(jnp.asarray(K), jnp.asarray(Lam), zeta))
    # two factorizations of the same design (chol(Λ) vs chol(Λ⁻¹)): 1e-10 relative.
    assert rel(a, b) < 1e-10


def test_per_axis_ratios():
    K = random_spd(6, seed=7, scale=300.0)
    Lam = random_spd(6, seed=8, scale=2.0)
    Kj, Lj = jnp.asarray(K), jnp.asarray(Lam)
    D1 = np.asarray(inertia_damping(Kj, Lj, 1.0))
    # equal per-axis ratios equal the scalar case, and are exactly ξ·D₁ (1e-14 relative:
    # √ξ·D·√ξ vs ξ·D differ by one rounding).
    for z in (0.3, 0.7, 1.5):
        vec = np.asarray(inertia_damping(Kj, Lj, z * jnp.ones(6)))
        sca = np.asarray(inertia_damping(Kj, Lj, z))
        assert rel(vec, sca) < 1e-14
        assert rel(sca, z * D1) < 1e-14
        vec_inv = inertia_damping_from_inverse(Kj, jnp.asarray(np.linalg.inv(Lam)), z * jnp.ones(6))
        assert rel(vec_inv, z * D1) < 1e-10
    # different ratios: the documented diag(√ξ) D₁ diag(√ξ) (diagonal entries scale by ξ_i)
    zeta = np.array([0.5, 1.0, 2.0, 0.7, 0.9, 1.1])
    D = np.asarray(inertia_damping(Kj, Lj, zeta))
    s = np.sqrt(zeta)
    assert rel(D, s[:, None] * D1 * s[None, :]) < 1e-14
    np.testing.assert_allclose(np.diag(D), zeta * np.diag(D1), rtol=1e-13)
    assert np.linalg.eigvalsh(D).min() > 0  # still SPD


def test_unit_mass_damping_values():
    K = np.diag([400.0, 100.0, 25.0, 9.0, 4.0, 1.0])
    K[0, 1] = K[1, 0] = 50.0  # off-diagonal stiffness is ignored by the per-axis rule
    zeta = np.array([1.0, 0.5, 2.0, 1.0, 0.7, 1.0])
    D = np.asarray(unit_mass_damping(jnp.asarray(K), jnp.asarray(zeta)))
    # 2ξ√K_ii; the library adds 1e-12 under the root (relative effect ≤ 1e-12/(2·K_ii)).
    np.testing.assert_allclose(D, np.diag(2 * zeta * np.sqrt(np.diag(K))), rtol=1e-12, atol=0)
    Ds = np.asarray(unit_mass_damping(jnp.asarray(K), 0.5))  # scalar ratio broadcasts
    np.testing.assert_allclose(np.diag(Ds), np.sqrt(np.diag(K)), rtol=1e-12)
    # K_ii = 0 (null space off): damping ≈ 0 (2ξ·1e-6 from the 1e-12 floor)
    D0 = np.asarray(unit_mass_damping(jnp.zeros((3, 3)), 1.0))
    assert np.abs(D0).max() < 1e-5


def test_task_inverse_inertia():
    rng = np.random.default_rng(4)
    J = rng.standard_normal((6, 7))
    M = random_spd(7, seed=5)
    A = np.asarray(task_inverse_inertia(jnp.asarray(J), jnp.asarray(M), 0.1))
    # J M⁻¹ Jᵀ + λ² I by a Cholesky solve, cond(M) ≲ 30: 1e-12 relative.
    assert rel(A, J @ np.linalg.solve(M, J.T) + 0.01 * np.eye(6)) < 1e-12


# ---- gradients of the damping design -----------------------------------------------------------

M7 = random_spd(7, seed=9, scale=0.5)


null_damping = inertia_damping


@pytest.mark.parametrize(
    "name",
    ["generic", "isotropic", "proportional", "zero_entry", "zero"],
)
def test_inertia_damping_gradients_finite(name):
    """Finite derivatives w.r.t. K, M and ξ at K with repeated generalized eigenvalues
    (isotropic K; K ∝ M, all seven equal) and with zero stiffness (K_null = 0 is allowed)."""
    K = {
        "generic": random_spd(7, seed=11, scale=10.0),
        "isotropic": 10.0 * np.eye(7),
        "proportional": 10.0 * M7,  # K v = λ M v: one eigenvalue of multiplicity 7
        "zero_entry": np.diag([10.0, 10.0, 0.0, 10.0, 10.0, 10.0, 10.0]),
        "zero": np.zeros((7, 7)),
    }[name]
    zeta = jnp.full(7, 0.9)
    args = (jnp.asarray(K), jnp.asarray(M7), zeta)
    D = np.asarray(null_damping(*args))
    assert np.all(np.isfinite(D))
    if name == "zero":
        assert np.all(D == 0.0)  # no stiffness, no damping
    jf, jr = null_jacs(*args)
    big = max(np.abs(np.asarray(a)).max() for a in jf)
    print(f"\n{name}: largest derivative {big:.3g}")
    for a, b in zip(jf, jr, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
        # forward and reverse mode agree (same linear map): 1e-7 of the largest entry of the
        # whole Jacobian. At a zero stiffness entry the exact dD/dK is infinite (d√k/dk at 0);
        # the fixed iteration gives a finite ~3e4, a degree-~3^12 polynomial's derivative that
        # forward and reverse mode round differently (measured 1e-8 of the largest entry).
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-7 * max(big, 1.0))
    if name in ("generic", "isotropic", "proportional"):
        # smooth there (sqrt of an SPD matrix): central differences, eps = 1e-6, K ~ 10 and
        # D ~ 1: error ~1e-9 absolute; atol = rtol = 1e-6.
        check_grads(
            lambda S, M, z: null_damping(S + S.T, M, z),  # symmetric perturbations of K
            (args[0] / 2.0, args[1], args[2]),
            order=1,
            modes=("fwd", "rev"),
            eps=1e-6,
            atol=1e-6,
            rtol=1e-6,
        )


@pytest.mark.parametrize("name", ["isotropic", "zero_entry"])
def test_unit_mass_damping_gradients_finite(name):
    K = {"isotropic": 300.0 * np.eye(6), "zero_entry": np.diag([300.0, 300, 0, 10, 10, 10])}[name]
    g = jax.jacfwd(dmp.unit_mass_damping, argnums=(0, 1))(jnp.asarray(K), jnp.ones(6))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


def test_task_damping_gradients_isotropic():
    """inertia_damping_from_inverse (the task-space path) at K_task = 300 I and at K ∝ Λ."""
    rng = np.random.default_rng(12)
    J = jnp.asarray(rng.standard_normal((6, 7)))
    M = jnp.asarray(random_spd(7, seed=13))
    A = task_inverse_inertia(J, M)
    Lam = np.linalg.inv(np.asarray(A))
    for K in (300.0 * np.eye(6), 50.0 * Lam / np.abs(Lam).max()):

        def f(S, J):
            return task_path(S, J, M)

        args = (jnp.asarray(K / 2.0), J)
        assert np.all(np.isfinite(np.asarray(f(*args))))
        # the path through J adds Cholesky solves (cond(A) ~1e2): same tolerance reasoning as
        # above with |D| ~ 1e2: atol = rtol = 1e-5.
        check_grads(f, args, order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)


def _scans(jaxpr) -> int:
    """Scans in a jaxpr, nested ones included (the Newton–Schulz iteration is one)."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "scan"
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            count += _scans(sub)
    return count


def test_spd_sqrtm_result_saved_by_the_step_policy():
    # Under jax.checkpoint with the episode step's policy the root is a saved residual: the
    # backward pass does not run the iteration again to recompute it (one scan fewer than
    # with nothing saved: the forward iteration, the recomputation, the Fréchet pass), and
    # the gradient is the same (the same operations on the same values: rounding only).
    from nsi_jax.simulation.loop import STEP_POLICY

    A = jnp.asarray(REPEATED["diag(2,2,5)"]) + 0.3 * jnp.eye(3)

    def loss(policy):
        # the root times X (as the damping's F S Fᵀ): its derivative needs the root itself
        step = jax.checkpoint(lambda X: dmp.spd_sqrtm(X @ X.T) @ X, policy=policy)
        return lambda X: jnp.sum(jnp.sin(step(X)))

    grads = {}
    for name, policy in (("saved", STEP_POLICY), ("none", None)):
        grads[name] = jax.grad(loss(policy))
        grads[name + "_scans"] = _scans(jax.make_jaxpr(grads[name])(A).jaxpr)
    assert grads["saved_scans"] == grads["none_scans"] - 1
    np.testing.assert_allclose(grads["saved"](A), grads["none"](A), rtol=1e-13, atol=0)
