"""Null-space bases and projectors on random matrices (null space, projector identities,
finite values and gradients at singular and rank-deficient Jacobians).

Precision tests run in float64 (x64 is on inside each test of this module). Tolerances are
stated next to each
assertion: "exact" identities hold to ~1e-12 relative in float64 for the well-conditioned
random problems used here (J Gaussian, M = A Aᵀ + n I, so cond(M) ≲ 10).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FIXTURES, mj_J_M, random_states
from jax.test_util import check_grads


@pytest.fixture(autouse=True)
def _x64():
    """float64 for every test of this module, without switching x64 on for other modules."""
    with jax.enable_x64(True):
        yield


import nsi_jax  # noqa: E402
from nsi_jax.benchmarks import cofactors  # noqa: E402
from nsi_jax.law import nullspace as ns  # noqa: E402

KINDS = ("cofactor", "partitioned", "partitioned_scaled", "orthonormal", "auto")  # auto: max_volume
# for r ≥ 2 (checked in test_finite_at_singular_jacobian, so not compiled twice here)
# XLA's backend optimizations dominate the compile time of the derivative programs and buy
# nothing for the few evaluations a test makes (values are the same).
JIT_OPTS = {"xla_backend_optimization_level": 0}


def kinds_for(n: int) -> tuple[str, ...]:
    return tuple(k for k in KINDS if not (k == "cofactor" and n != 7))


def random_problem(n: int, seed: int, m: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian J (m, n) and a well-conditioned SPD M = A Aᵀ + n I (n, n)."""
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((m, n))
    A = rng.standard_normal((n, n))
    return J, A @ A.T + n * np.eye(n)


def rank5(n: int, seed: int) -> np.ndarray:
    """A 6×n Jacobian of rank 5: one row is a combination of the others (exact in floats
    only up to rounding), plus one with an exactly zero row (exact rank 5)."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((6, 5)) @ rng.standard_normal((5, n))


def cofactor_definition(J: np.ndarray) -> np.ndarray:
    """The seed's definition, written out with numpy: z_i = (−1)^{n+i} det(J_i), 1-based i."""
    n = J.shape[1]
    return np.array(
        [(-1) ** (n + i) * np.linalg.det(np.delete(J, i - 1, axis=1)) for i in range(1, n + 1)]
    )


def rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300))


# ---- jitted functions shared by all tests (one compile per shape and kind) -------------------


@functools.cache
def jit_all(kind: str):
    """Z, damped and exact P₃, damped P₁ of one basis kind, in one compiled function."""

    def f(J, M):
        Z = ns.basis(J, kind)
        return {
            "Z": Z,
            "P": ns.projector_dynamic(Z, M),
            "P0": ns.projector_dynamic(Z, M, 0.0),
            "Pkin": ns.projector_kinematic(Z),
        }

    return jax.jit(f)


@functools.cache
def jit_cofactor(method: str):
    return jax.jit(lambda J: cofactors.basis_cofactor(J, method))


def jit_pdyn(kind: str, eps: float = ns.EPS_PROJECTOR):
    key = "P0" if eps == 0.0 else "P"
    assert eps in (0.0, ns.EPS_PROJECTOR)
    return lambda J, M: jit_all(kind)(J, M)[key]


khatib = jax.jit(ns.projector_khatib)
both_partitioned = jax.jit(
    lambda J, cols: (ns.basis_partitioned(J, cols), ns.basis_partitioned_scaled(J, cols)),
    static_argnums=1,
)


# ---- bases ------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", cofactors.COFACTOR_METHODS)
def test_cofactor_equals_definition(method):
    """Every cofactor implementation equals the numpy definition to 1e-12 relative (float64;
    6×6 dets of O(1) entries, exact up to rounding)."""
    for seed in range(3):
        J, _ = random_problem(7, seed)
        z = jit_cofactor(method)(J)
        assert z.shape == (1, 7)
        assert rel(z[0], cofactor_definition(J)) < 1e-12


def test_cofactor_derivative_equals_jacobi_formula():
    """The default expansion's custom JVP (coefficients = 5×5 minors), in fwd and rev mode,
    equals Jacobi's formula ∂det(A)/∂A_kl = det(A)·(A⁻¹)_lk applied to each minor J_i with
    numpy, to 1e-11 relative."""
    J, _ = random_problem(7, seed=3)
    ref = np.zeros((7, 6, 7))
    for i in range(7):
        Ji = np.delete(J, i, axis=1)
        grad_i = (-1) ** (7 + i + 1) * np.linalg.det(Ji) * np.linalg.inv(Ji).T  # (6, 6)
        ref[i][:, [c for c in range(7) if c != i]] = grad_i
    for jac in (jax.jacfwd, jax.jacrev):
        D = jax.jit(jac(lambda J: ns.basis_cofactor(J)[0]))(J)
        assert rel(D, ref) < 1e-11


@pytest.mark.parametrize("n", [7, 8, 9])
def test_bases_null_and_full_rank(n):
    """J Zᵀ = 0 to 1e-13·‖J‖‖Z‖ (rounding) and Z has full row rank (σ_min/σ_max > 1e-3 for
    these random problems) for every basis."""
    J, M = random_problem(n, seed=n)
    for kind in kinds_for(n):
        Z = np.asarray(jit_all(kind)(J, M)["Z"])
        assert Z.shape == (n - 6, n), kind
        resid = np.abs(J @ Z.T).max() / (np.abs(J).max() * np.abs(Z).max())
        assert resid < 1e-13, (kind, resid)
        sv = np.linalg.svd(Z, compute_uv=False)
        assert sv.min() / sv.max() > 1e-3, (kind, sv)
    Zo = np.asarray(jit_all("orthonormal")(J, M)["Z"])
    np.testing.assert_allclose(Zo @ Zo.T, np.eye(n - 6), atol=1e-13)  # orthonormal rows


@pytest.mark.parametrize("n", [7, 8, 9])
def test_partitioned_equals_scaled_over_det(n):
    """Z = Z̄ / det(J_m) to 1e-11 relative, for the default and a custom column split; for
    r = 1 and the default split, Z̄ is the cofactor basis (1e-12)."""
    J, _ = random_problem(n, seed=10 + n)
    r = n - 6
    for cols in (None, tuple(range(0, 2 * r, 2))):
        Z, Zs = both_partitioned(J, cols)
        red = tuple(range(n - r, n)) if cols is None else cols
        main = [c for c in range(n) if c not in red]
        det_m = np.linalg.det(J[:, main])
        assert rel(np.asarray(Zs) / det_m, Z) < 1e-11, cols
        assert rel(np.asarray(Z)[:, list(red)], np.eye(r)) == 0.0  # the I_r block, exactly
        assert np.abs(J @ np.asarray(Z).T).max() < 1e-12
    if n == 7:
        assert rel(both_partitioned(J, None)[1], cofactor_definition(J)[None]) < 1e-12


def best_split(J: np.ndarray) -> tuple[list[int], list[int], float]:
    """numpy: (main columns S, redundant columns R, det J_S) of the largest |6×6 minor|."""
    n = J.shape[1]
    subsets = list(itertools.combinations(range(n), 6))
    dets = [np.linalg.det(J[:, list(S)]) for S in subsets]
    k = int(np.argmax(np.abs(dets)))
    return list(subsets[k]), [c for c in range(n) if c not in subsets[k]], float(dets[k])


def minor_ratio(J: np.ndarray, ratio: float = ns.FADE_RATIO_MAX_VOLUME) -> float:
    """x of basis_max_volume, numpy: x² = u²·(1/h_r² + 1/h_c²)/a², u the largest |maximal
    minor|, h_r = ∏‖J_i‖ (rows), h_c² = Σ_S ∏_{j∈S} ‖c_j‖² (columns; every 6-subset S)."""
    norms2 = np.sum(J * J, axis=0)
    h_c2 = sum(np.prod(norms2[list(S)]) for S in itertools.combinations(range(J.shape[1]), 6))
    h_r2 = np.prod(np.sum(J * J, axis=1))
    return abs(best_split(J)[2]) * np.sqrt(1 / h_r2 + 1 / h_c2) / ratio


def fade_expected(J: np.ndarray) -> float:
    """The documented fade factor of basis_max_volume: 1 for x ≥ 1, 1 − (1 − x²)³ below."""
    x = minor_ratio(J)
    return 1.0 if x >= 1.0 else 1.0 - (1.0 - x * x) ** 3


@pytest.mark.parametrize("n", [7, 8, 9])
def test_max_volume_is_best_split(n):
    """basis_max_volume = the partitioned basis [−(J_S⁻¹ J_R)ᵀ, I] on the split of largest
    |det J_S| (numpy, every split) times K·f(x) (:func:`fade_expected`), to 1e-12 relative, for
    columns scaled over four decades and a singular default J_m. The unit-scale basis has
    entries ≤ 1 and singular values in [1, √(1 + 6r)] (maximal-volume property; 1e-12
    rounding). Where f = 1 the damped P₃ equals the undamped one to 1e-11 relative (the
    damping ε/(K²κ) ≤ 1e-12 for these cond(M) ≲ 10 inertias) and Khatib's to 1e-8 (rounding:
    cond(J) ~ 1e4; measured 2e-10). Such column scales make some of these J nearly singular
    at the scale of their largest columns (σ_min/σ_max ~ 1e-4: f = 5e-5 at n = 7, seed 2)."""
    r = n - 6
    unfaded = 0
    for seed in range(3):
        J, M = random_problem(n, seed=90 + seed)
        J = J * np.logspace(-2, 2, n)[np.random.default_rng(seed).permutation(n)]
        if seed == 2:
            # the default split's J_m is singular; the factor keeps the best split unique (with
            # an exact copy, swapping the two columns ties |det J_S| and rounding picks)
            J[:, n - r - 1] = 1.25 * J[:, 0]
        S, R, _ = best_split(J)
        Z_unit = np.zeros((r, n))
        Z_unit[:, S] = -np.linalg.solve(J[:, S], J[:, R]).T
        Z_unit[:, R] = np.eye(r)
        g = fade_expected(J)
        out = jit_all("auto" if n > 7 else "max_volume")(J, M)  # auto: shares the compile
        Z, P = np.asarray(out["Z"]), np.asarray(out["P"])
        assert rel(Z, ns.SCALE_MAX_VOLUME * g * Z_unit) < 1e-12, seed
        assert np.abs(Z_unit).max() <= 1.0 + 1e-12
        sv = np.linalg.svd(Z_unit, compute_uv=False)
        assert sv.min() >= 1.0 - 1e-12 and sv.max() <= np.sqrt(1 + 6 * r) + 1e-12, sv
        if g == 1.0:
            unfaded += 1
            Pk, P0 = np.asarray(khatib(J, M)), np.asarray(out["P0"])
            assert np.linalg.norm(P - Pk) / np.linalg.norm(Pk) < 1e-8, seed
            assert np.linalg.norm(P - P0) / np.linalg.norm(P0) < 1e-11, seed
    assert unfaded >= 1  # measured: 1, 1 and 3 of the 3 for n = 7, 8, 9


# ---- projectors -------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [7, 8, 9])
@pytest.mark.parametrize("eps", [0.0, ns.EPS_PROJECTOR])
def test_dynamic_projector_properties(n, eps):
    """P₃ from every basis: P² = P, J M⁻¹ P = 0, P Jᵀ = 0 and P = Khatib's I − Jᵀ Λ J M⁻¹.

    Tolerance 1e-9 absolute (|P| = O(1)): rounding is ~1e-13 for eps = 0; the default damping
    changes P by ε/ρ ≈ 1e-10 for the orthonormal basis (ρ = O(1)) and far less for the
    cofactor-type bases (ρ ≈ det(J Jᵀ) ≈ 1e3).
    """
    J, M = random_problem(n, seed=20 + n)
    Pk = np.asarray(khatib(J, M))
    Minv = np.linalg.inv(M)
    for kind in kinds_for(n):
        P = np.asarray(jit_pdyn(kind, eps)(J, M))
        np.testing.assert_allclose(P @ P, P, atol=1e-9, err_msg=kind)
        np.testing.assert_allclose(J @ Minv @ P, 0.0, atol=1e-9, err_msg=kind)
        np.testing.assert_allclose(P @ J.T, 0.0, atol=1e-9, err_msg=kind)
        np.testing.assert_allclose(P, Pk, atol=1e-9, err_msg=kind)
    # Khatib itself against a numpy transcription with explicit inverses (1e-12)
    Lam = np.linalg.inv(J @ Minv @ J.T)
    np.testing.assert_allclose(Pk, np.eye(n) - J.T @ Lam @ J @ Minv, atol=1e-12)


@pytest.mark.parametrize("n", [7, 8, 9])
def test_kinematic_projector(n):
    """P₁ = I − J⁺J (numpy pinv), symmetric, idempotent, for every basis (1e-9 absolute, as
    for P₃)."""
    J, M = random_problem(n, seed=30 + n)
    ref = np.eye(n) - np.linalg.pinv(J) @ J
    for kind in kinds_for(n):
        P = np.asarray(jit_all(kind)(J, M)["Pkin"])
        np.testing.assert_allclose(P, ref, atol=1e-9, err_msg=kind)
        np.testing.assert_allclose(P, P.T, atol=1e-12, err_msg=kind)
        np.testing.assert_allclose(P @ P, P, atol=1e-9, err_msg=kind)


def test_no_redundancy_gives_zero():
    """r = 0 (6×6 J): every basis is (0, 6) and both projectors are exactly 0; Khatib's form is
    0 up to rounding (1e-10)."""
    J, M = random_problem(6, seed=6)
    for kind in ("auto", "partitioned", "partitioned_scaled", "orthonormal"):
        Z = ns.basis(J, kind)
        assert Z.shape == (0, 6), kind
        assert np.array_equal(ns.projector_dynamic(Z, M), np.zeros((6, 6)))
        assert np.array_equal(ns.projector_kinematic(Z), np.zeros((6, 6)))
    np.testing.assert_allclose(khatib(J, M), 0.0, atol=1e-10)


def test_projector_independent_of_basis_scaling():
    """P₃ is unchanged by Z → A Z for invertible A (r = 2; exact formula, 1e-10)."""
    J, M = random_problem(8, seed=8)
    Z = ns.basis_orthonormal(J)
    A = np.array([[2.0, 0.3], [-0.7, 0.5]])
    np.testing.assert_allclose(
        ns.projector_dynamic(A @ Z, M, 0.0), ns.projector_dynamic(Z, M, 0.0), atol=1e-10
    )


def test_regularized_distance_from_exact():
    """Default damping vs the exact projector at regular random postures: relative Frobenius
    distance below 1e-6 for every basis (measured: ~1e-13 for cofactor-type bases on Gaussian
    J, ~1e-10 for unit-scale bases; ~1e-8 for a Panda-like scale with manipulability ~0.1),
    and for r = 1 it equals the predicted fade P·ρ/(ρ+ε), ρ = z M zᵀ / (tr(M)/n), to 1e-9."""
    worst: dict[str, float] = {}
    for seed in range(8):
        J, M = random_problem(7, seed=100 + seed)
        # second family: Panda-like magnitudes (linear rows ~0.3 m, angular rows ~1)
        Jp = J * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])[:, None]
        for JJ in (J, Jp):
            for kind in kinds_for(7):
                P0 = np.asarray(jit_pdyn(kind, 0.0)(JJ, M))
                Pe = np.asarray(jit_pdyn(kind)(JJ, M))
                d = np.linalg.norm(Pe - P0) / np.linalg.norm(P0)
                worst[kind] = max(worst.get(kind, 0.0), d)
                if kind == "cofactor":
                    z = cofactor_definition(JJ)
                    rho = z @ M @ z / (np.trace(M) / 7)
                    np.testing.assert_allclose(
                        d, ns.EPS_PROJECTOR / (rho + ns.EPS_PROJECTOR), rtol=1e-3, atol=1e-15
                    )
                    np.testing.assert_allclose(Pe, P0 * rho / (rho + ns.EPS_PROJECTOR), atol=1e-9)
    print("max relative distance, regularized vs exact P_dyn:", worst)
    assert max(worst.values()) < 1e-6, worst


# ---- singular J: finite values and gradients ----------------------------------------------------


def _singular_cases(n: int) -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(n)
    zero_row = rng.standard_normal((6, n))
    zero_row[4] = 0.0  # exact rank 5: every 6×6 minor is exactly 0
    equal_cols = rng.standard_normal((6, n))
    equal_cols[:, 1] = equal_cols[:, 0]  # full rank, but J_m (first 6 columns) singular
    rank4 = rng.standard_normal((6, 4)) @ rng.standard_normal((4, n))
    return [
        ("zero_row", zero_row),
        ("rank5", rank5(n, n)),
        ("rank4", rank4),
        ("equal_cols", equal_cols),
    ]


@functools.cache
def jit_grads(kind: str):
    """Z, P, jacfwd of Z wrt J and grad (rev) of a scalar of P wrt J and M, in one jit."""
    W = jnp.asarray(np.random.default_rng(0).standard_normal((9, 9)))

    def f_P(J, M):
        n = J.shape[1]
        return jnp.sum(W[:n, :n] * ns.projector_dynamic(ns.basis(J, kind), M))

    def f_Z(J):
        return ns.basis(J, kind)

    return jax.jit(
        lambda J, M: (
            f_Z(J),
            ns.projector_dynamic(ns.basis(J, kind), M),
            jax.jacfwd(f_Z)(J),
            jax.grad(f_P, argnums=(0, 1))(J, M),
        ),
        compiler_options=JIT_OPTS,
    )


@pytest.mark.parametrize("n", [7, 8])
def test_finite_at_singular_jacobian(n):
    """Cofactor, scaled, max-volume and auto bases and the damped P₃ at exactly singular J
    (rank 5 or 4), or J_m singular: finite values, finite jacfwd of Z and finite jax.grad of a
    scalar of P w.r.t. J and M; P fades to ~0 (|P| < 1e-6) where J is rank-deficient, and Z
    is exactly 0 for a zero row. Where only the default J_m is singular (J of full rank), the
    scaled basis loses rank (the damping keeps Z M Zᵀ SPD) while the max-volume basis, auto
    for r ≥ 2, still gives the exact projector (1e-9 absolute, as the projector tests)."""
    _, M = random_problem(n, seed=40 + n)
    # "auto" is the cofactor basis for r = 1 and the max-volume one for r ≥ 2 (checked here,
    # so its derivatives are covered by those kinds without compiling it again)
    # (r = 3 at singular J: tests/test_controller.py::test_default_projector_finite_at_singular)
    kinds = {7: ("cofactor", "partitioned_scaled"), 8: ("max_volume", "partitioned_scaled")}[n]
    for name, J in _singular_cases(n):
        np.testing.assert_array_equal(
            jit_all("auto")(J, M)["Z"], jit_all(kinds[0])(J, M)["Z"], err_msg=name
        )
        for kind in kinds:
            outs = jax.tree_util.tree_leaves(jit_grads(kind)(J, M))
            for leaf in outs:
                assert np.all(np.isfinite(np.asarray(leaf))), (name, kind)
            Z, P = outs[0], outs[1]
            if name != "equal_cols":
                assert np.abs(P).max() < 1e-6, (name, kind, np.abs(P).max())
            elif kind == "max_volume":
                np.testing.assert_allclose(P, khatib(J, M), atol=1e-9, err_msg=name)
            if name == "zero_row":
                assert np.array_equal(np.asarray(Z), np.zeros_like(Z)), (name, kind)


def test_cofactor_expansion_second_derivatives_finite_at_singular():
    """The default cofactor expansion is a polynomial: even its Hessian is finite at an exactly
    singular J (zero row). (jnp.linalg.det, used by the "minors_det" method, has a finite first
    derivative there but a NaN second derivative; "lu_adjugate" has NaN first derivatives.)"""
    J = _singular_cases(7)[0][1]
    H = jax.jit(jax.hessian(lambda J: jnp.sum(ns.basis_cofactor(J) ** 3)))(J)
    assert np.all(np.isfinite(np.asarray(H)))


def test_fades_smoothly_towards_singularity():
    """Along J(t) = J_sing + t·ΔJ (r = 1, cofactor basis) the damped P_ε is the exact P₃ times
    the fade factor w = ρ/(ρ+ε), ρ ∝ t²: w decreases monotonically to 0 as t → 0, P_ε agrees
    with P₃ to 1e-6 relative once ρ ≫ ε, and P_ε = 0 at t = 0."""
    J0 = rank5(7, 3)
    dJ, M = random_problem(7, seed=77)
    fades = []
    for t in (1.0, 1e-1, 1e-3, 1e-5, 1e-7, 1e-9, 1e-11):
        Jt = J0 + t * dJ
        Pe = np.asarray(jit_pdyn("cofactor")(Jt, M))
        P0 = np.asarray(jit_pdyn("cofactor", 0.0)(Jt, M))
        w = np.linalg.norm(Pe) / np.linalg.norm(P0)
        np.testing.assert_allclose(Pe, w * P0, atol=1e-9 * np.abs(P0).max())  # a pure fade
        fades.append(w)
        if t >= 1e-3:
            assert 1.0 - w < 1e-6, (t, w)
    assert all(a >= b for a, b in itertools.pairwise(fades)), fades
    assert fades[-1] < 1e-3, fades
    np.testing.assert_array_equal(jit_pdyn("cofactor")(J0 * 0.0, M), np.zeros((7, 7)))


@pytest.mark.parametrize("kind", ["cofactor", "partitioned", "partitioned_scaled"])
def test_check_grads_regular(kind):
    """P₃(Z(J), M) against central finite differences (jax.test_util defaults for float64),
    fwd and rev, first order, wrt J and M at a regular point."""
    J, M = random_problem(7, seed=50)
    check_grads(
        jax.jit(lambda J, M: ns.projector_dynamic(ns.basis(J, kind), M)),
        (J, M),
        order=1,
        modes=("fwd", "rev"),
    )


# ---- task inertia, J̄, vmap, float32, errors ---------------------------------------------------


def test_task_inertia_and_consistent_inverse():
    """Λ = (J M⁻¹ Jᵀ + d² I)⁻¹ and J̄ = M⁻¹ Jᵀ Λ against numpy inverses (1e-10 relative);
    J J̄ = I (1e-12) without damping, and Khatib's P = I − Jᵀ J̄ᵀ (1e-10)."""
    J, M = random_problem(7, seed=60)
    Minv = np.linalg.inv(M)
    for d in (0.0, 0.3):
        Lam = np.asarray(ns.task_inertia(J, M, d))
        ref = np.linalg.inv(J @ Minv @ J.T + d**2 * np.eye(6))
        assert rel(Lam, ref) < 1e-10
        np.testing.assert_array_equal(Lam, Lam.T)
        Jbar = np.asarray(ns.dynamically_consistent_inverse(J, M, Lam))
        assert Jbar.shape == (7, 6)
        assert rel(Jbar, Minv @ J.T @ ref) < 1e-10
        if d == 0.0:
            np.testing.assert_allclose(J @ Jbar, np.eye(6), atol=1e-12)
            np.testing.assert_allclose(
                np.eye(7) - J.T @ Jbar.T, khatib(J, M), atol=1e-10
            )  # Jᵀ Λ J M⁻¹ = Jᵀ J̄ᵀ


def test_vmap_equals_loop():
    """vmap over a batch of 4 arms equals a Python loop (1e-12)."""
    Js, Ms = zip(*(random_problem(7, seed=70 + i) for i in range(4)), strict=True)
    Js, Ms = np.stack(Js), np.stack(Ms)
    batched = jax.jit(jax.vmap(lambda J, M: ns.projector_dynamic(ns.basis(J), M)))(Js, Ms)
    for i in range(4):
        np.testing.assert_allclose(batched[i], jit_pdyn("auto")(Js[i], Ms[i]), atol=1e-12)


def test_float32():
    """float32 in, float32 out; P₃ from every basis (r = 1; r = 2: the auto max-volume one)
    within 1e-4 of the float64 Khatib projector (cond ≲ 10 problems; float32 rounding ~1e-6
    times small condition factors)."""
    for n, kinds in ((7, kinds_for(7)), (8, ("auto",))):
        J, M = random_problem(n, seed=80)
        Pk = np.asarray(khatib(J, M))
        J32, M32 = J.astype(np.float32), M.astype(np.float32)
        for kind in kinds:
            out = jit_all(kind)(J32, M32)
            Z, P = out["Z"], out["P"]
            assert Z.dtype == jnp.float32
            assert P.dtype == jnp.float32
            np.testing.assert_allclose(P, Pk, atol=1e-4, err_msg=kind)


def test_max_volume_switch_is_invisible():
    """Along a path J(t) (r = 2, Panda-like row scales) on which the max-volume split changes,
    the damped P₃ of the auto basis stays within 1e-8 relative of Khatib's at every t: a
    switch of the (non-hysteretic) split moves P by less than the ε fade, about 1e-10 here
    (cond(M) ≲ 10, so ε/κ ≲ 1e-9), i.e. P is continuous to that level."""
    J0, M = random_problem(8, seed=120)
    J1, _ = random_problem(8, seed=121)
    rows = np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])[:, None]
    splits, worst = set(), 0.0
    for t in np.linspace(0.0, 1.0, 41):
        J = rows * ((1.0 - t) * J0 + t * J1)
        splits.add(tuple(best_split(J)[1]))
        P = np.asarray(jit_pdyn("auto")(J, M))
        Pk = np.asarray(khatib(J, M))
        worst = max(worst, np.linalg.norm(P - Pk) / np.linalg.norm(Pk))
    print(f"{len(splits)} splits along the path, max |P - P_khatib| / |P_khatib| = {worst:.1e}")
    assert len(splits) >= 2, splits  # the path does cross a switch
    assert worst < 1e-8


# ---- r ≥ 2: exact away from singularities, on arm fixtures and at any task units ------------
# J and M from MuJoCo's C API in float64 (no MJX compile); one small jit per shape.

ARMS_R23 = ("panda_rail", "panda_xyrail")  # r = 2 (rail + Panda) and r = 3 (x-y gantry + Panda)


@functools.cache
def arm_terms(robot_id: str, count: int = 200, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Stacked J (count, 6, n) and M (count, n, n) at random postures inside the limits."""
    robot = nsi_jax.load_robot(str(FIXTURES / robot_id))
    q, _ = random_states(robot, count, seed=seed)
    Js, Ms = zip(*(mj_J_M(robot, qi) for qi in q), strict=True)
    return np.stack(Js), np.stack(Ms)


def exact_null_torque(J: np.ndarray, M: np.ndarray, tau0: np.ndarray) -> np.ndarray:
    """The exact law M Zᵀ (Z M Zᵀ)⁻¹ Z τ₀, Z orthonormal from numpy's SVD (undamped)."""
    Z = np.linalg.svd(J)[2][J.shape[0] :]
    return M @ Z.T @ np.linalg.solve(Z @ M @ Z.T, Z @ tau0)


project_auto = jax.jit(jax.vmap(lambda J, M, tau0: ns.project_dynamic(ns.basis(J), M, tau0)))


@pytest.mark.parametrize("robot_id", ARMS_R23)
def test_default_projection_exact_on_arms(robot_id):
    """r = 2 and r = 3 arms, 200 random postures (not only near home): the default projected
    torque P₃ τ₀ (auto basis, default ε) equals the exact law to 1e-8 relative wherever the
    chosen minor is not small (x ≥ 1, no fade), and at every posture here. Measured max
    4.8e-12 (panda_rail) and 9.3e-12 (panda_xyrail): the ε damping at the basis size K
    (ε/(K²κ), κ ≥ 0.007); the earlier absolute fade u/√(u² + 0.1²) gave 1.6e-7 and 1.4e-7."""
    Js, Ms = arm_terms(robot_id)
    tau0 = np.random.default_rng(5).normal(size=Js.shape[:1] + Js.shape[2:]) * 10.0  # N m
    out = np.asarray(project_auto(Js, Ms, tau0))
    errs, faded = [], []
    for J, M, t0, o in zip(Js, Ms, tau0, out, strict=True):
        ref = exact_null_torque(J, M, t0)
        errs.append(np.linalg.norm(o - ref) / np.linalg.norm(ref))
        if fade_expected(J) < 1.0:
            faded.append(np.linalg.svd(J, compute_uv=False)[-1])
    worst = max(errs)
    print(
        f"\n{robot_id}: P τ₀ vs exact, max {worst:.2e} over {len(errs)} postures; "
        f"{len(faded)} in the fade zone (σ_min(J) ≤ {max(faded, default=0.0):.3f})"
    )
    assert worst < 1e-8, worst
    assert len(faded) <= 2, faded  # the fade zone is rare at random postures (measured 1, 0)


@pytest.mark.parametrize("n", [8, 9])
def test_max_volume_independent_of_task_units(n):
    """Scaling the task rows of J (units: m ↔ mm, rad ↔ mrad) does not change its null space,
    hence not P₃; the auto basis is unchanged too (its split and its minor ratio do not see
    row scales: 1e-12 relative) and the damped P₃ stays within 1e-10 of Khatib's for rows
    scaled 1e-3..1e3, and for all of J scaled by 1e-20..1e15 (no overflow or underflow of the
    minors: the basis works on J over a power of two). An absolute fade on the minor shrank Z
    with the units instead (at linear rows × 1e-3 it faded P₃ to about 0)."""
    robot_id = {8: "panda_rail", 9: "panda_xyrail"}[n]
    Js, Ms = arm_terms(robot_id)
    J, M = Js[0], Ms[0]
    Z = np.asarray(jit_all("auto")(J, M)["Z"])
    row_scales = [(1e-3,) * 3 + (1.0,) * 3, (1e3,) * 3 + (1.0,) * 3, (1.0,) * 3 + (1e-3,) * 3]
    for scales in [*row_scales, (1e-20,) * 6, (1e15,) * 6]:
        Js_ = np.asarray(scales)[:, None] * J
        out = jit_all("auto")(Js_, M)
        assert rel(out["Z"], Z) < 1e-12, scales
        P, Pk = np.asarray(out["P"]), np.asarray(khatib(J, M))
        assert np.linalg.norm(P - Pk) / np.linalg.norm(Pk) < 1e-10, scales


def test_max_volume_finite_float32():
    """float32 (the episode engine's precision), r = 2 and r = 3: P₃ τ₀ and jax.grad of a
    scalar of it wrt J and M are finite where a row of J is near zero (1e-5..1e-40 of the
    others: below ~1e-9 the row is zero at float32 precision and the basis fades), for J = 0
    and for J scaled by 1e-30..1e30 (where minors, their squares and the Hadamard bounds
    would overflow or underflow without the power-of-two normalization); P₃ τ₀ of the scaled
    J is that of J to 1e-5 relative (float32 rounding; P₃ does not depend on the scale)."""
    rng = np.random.default_rng(9)
    for n in (8, 9):
        Jr, M = random_problem(n, seed=130 + n)
        tau0, w = rng.normal(size=(2, n)).astype(np.float32)
        cases = []
        for eps in (1e-5, 1e-9, 1e-12, 1e-20, 1e-40):
            J = Jr.copy()
            J[3] *= eps
            cases.append(J)
        scaled = [Jr * sc for sc in (1e-30, 1e-12, 1.0, 1e12, 1e30)]
        Js = np.stack([*cases, np.zeros((6, n)), *scaled]).astype(np.float32)

        def f(J, M, tau0=tau0, w=w):
            return jnp.dot(w, ns.project_dynamic(ns.basis(J), M, tau0))

        val, grads = jax.jit(jax.vmap(jax.value_and_grad(f, argnums=(0, 1)), (0, None)))(
            jnp.asarray(Js), jnp.asarray(M, jnp.float32)
        )
        for leaf in (val, *grads):
            assert leaf.dtype == jnp.float32
            assert np.all(np.isfinite(np.asarray(leaf))), n
        val = np.asarray(val)
        ref = val[len(cases) + 3]  # scale 1
        np.testing.assert_allclose(val[len(cases) + 1 :], ref, rtol=1e-5, err_msg=str(n))
        assert val[len(cases)] == 0.0  # J = 0: P = 0


def test_max_volume_fade_shape():
    """Along J(t) = J₅ + t·u₆ v₆ᵀ (J₅: a panda_rail J with σ_min set to 0 in its SVD, so
    σ_min(J(t)) = t) the auto basis is K·f(x)·Z_S (f of :func:`fade_expected`; 1e-8
    relative, rounding near the singularity): exactly K·Z_S while x ≥ 1, then shrinking
    monotonically to 0 at t = 0 (rounding level: J₅ is rank 5 only up to rounding).
    P₃ equals Khatib's to 1e-8 down to σ_min = 1e-3 (measured 7e-12 at 1.4e-3: the fade
    starts at σ_min ≈ 4.5e-3 and is ~x⁴ in ρ), and P₃, P₃ τ₀ and jax.grad of w·P₃ τ₀ wrt J
    and M are finite everywhere on the path and at J = 0 (P = 0 there)."""
    Js, Ms = arm_terms("panda_rail")
    J, M = Js[5], Ms[5]
    U, S, Vh = np.linalg.svd(J)
    J5 = U[:, :5] @ np.diag(S[:5]) @ Vh[:5]
    dJ = np.outer(U[:, 5], Vh[5])
    tau0 = np.random.default_rng(6).normal(size=8)
    w = np.random.default_rng(7).normal(size=8)

    def f(J, M):
        return jnp.dot(w, ns.project_dynamic(ns.basis(J), M, tau0))

    fg = jax.jit(lambda J, M: (f(J, M), jax.grad(f, argnums=(0, 1))(J, M)))
    fades = []
    for t in np.concatenate([np.logspace(-1, -6, 11), [0.0]]):
        Jt = J5 + t * dJ
        out = jit_all("auto")(Jt, M)
        val, grads = fg(Jt, M)
        for leaf in (out["Z"], out["P"], val, *grads):
            assert np.all(np.isfinite(np.asarray(leaf))), t
        g = fade_expected(Jt)
        fades.append(g)
        if t >= 1e-5:  # closer, the numpy reference loses digits (cond(J_S) ~ 1/t)
            S_, R_, _ = best_split(Jt)
            Z_unit = np.zeros((2, 8))
            Z_unit[:, S_] = -np.linalg.solve(Jt[:, S_], Jt[:, R_]).T
            Z_unit[:, R_] = np.eye(2)
            assert rel(out["Z"], ns.SCALE_MAX_VOLUME * g * Z_unit) < 1e-8, t
        elif t == 0.0:  # rank 5 up to rounding: minors ~1e-17, so Z ~ 1e-27 and P ~ 0
            assert np.abs(out["Z"]).max() < 1e-20 and np.abs(out["P"]).max() < 1e-12
        if t >= 1e-3:
            Pk = np.asarray(khatib(Jt, M))
            err = np.linalg.norm(np.asarray(out["P"]) - Pk) / np.linalg.norm(Pk)
            assert err < 1e-8, (t, err)
    assert fades[0] == 1.0 and fades[-2] < 1e-3 and fades[-1] < 1e-20, fades
    assert all(a >= b for a, b in itertools.pairwise(fades)), fades
    zero = fg(np.zeros((6, 8)), M)
    for leaf in jax.tree.leaves(zero):
        assert np.all(np.isfinite(np.asarray(leaf))) and not np.any(np.asarray(leaf))


@pytest.mark.parametrize("x", [0.5, 2.0])
def test_max_volume_check_grads(x):
    """P₃ τ₀ on the auto basis (r = 2) against central differences (jax.test_util tolerances
    for float64, step 1e-6: at σ_min(J) ~ 2e-3 the default 1e-4 leaves a truncation error
    ~(1e-4/2e-3)² ≈ 2e-3), fwd and rev, orders 1 and 2 (f is C² at x = 1), inside the fade
    zone (x = 0.5) and outside it (x = 2): J = J₅ + σ u₆ v₆ᵀ with σ chosen for that x."""
    Js, Ms = arm_terms("panda_rail")
    J, M = Js[5], Ms[5]
    U, S, Vh = np.linalg.svd(J)
    dJ = np.outer(U[:, 5], Vh[5])
    J5 = J - S[5] * dJ
    # x is linear in σ near the singularity to ~1e-3 here; scale σ so that x hits the target
    x1 = minor_ratio(J5 + 1e-3 * dJ)
    Jx = J5 + (1e-3 * x / x1) * dJ
    tau0 = np.random.default_rng(8).normal(size=8)
    check_grads(
        jax.jit(lambda J, M: ns.project_dynamic(ns.basis(J), M, tau0)),
        (Jx, M),
        order=2,
        modes=("fwd", "rev"),
        eps=1e-6,
    )


def test_errors():
    J8 = np.zeros((6, 8))
    with pytest.raises(ValueError, match="exactly one redundant"):
        ns.basis_cofactor(J8)
    with pytest.raises(ValueError, match="unknown basis kind"):
        ns.basis(J8, "nope")
    with pytest.raises(ValueError, match="distinct column indices"):
        ns.basis_partitioned(J8, cols=(1, 1))
    with pytest.raises(ValueError, match="distinct column indices"):
        ns.basis_partitioned_scaled(J8, cols=(3,))
    for ratio in (0.0, 1.5):
        with pytest.raises(ValueError, match="fade_ratio must be in"):
            ns.basis_max_volume(J8, fade_ratio=ratio)
    with pytest.raises(ValueError, match="unbatched"):
        ns.basis(np.zeros((2, 6, 7)))
    with pytest.raises(ValueError, match="fewer columns"):
        ns.basis(np.zeros((6, 5)))
    with pytest.raises(ValueError, match="unknown cofactor method"):
        cofactors.basis_cofactor(np.zeros((6, 7)), "nope")
