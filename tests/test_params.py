"""θ ⇄ Gains (tuning.params): bounds and definiteness by construction, round trips, freezing,
finite values and gradients at the bounds' extremes and at repeated eigenvalues.

float64 tests run inside ``jax.enable_x64(True)`` (the ``x64`` fixture); tolerances are stated
inline. Only the panda's bounds are needed: no simulation here.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import nsi_jax
import tuning
from nsi_jax.errors import ConfigError
from tuning.adam import adam
from tuning.params import INIT_MARGIN, Parameterization

KINDS = ("diagonal", "full")


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def specs(panda):
    return {k: Parameterization.for_robot(panda, kind=k) for k in KINDS}


# One compiled to_gains per (kind, dtype, batch) — shared by the tests.
_JIT: dict = {}


def to_gains(spec: Parameterization, theta, batched: bool = False):
    key = (spec, batched)
    if key not in _JIT:
        f = jax.vmap(spec.to_gains) if batched else spec.to_gains
        _JIT[key] = jax.jit(f)
    return _JIT[key](theta)


def random_theta(spec: Parameterization, rng, scale: float, dtype, batch: int | None = None):
    def draw(shape):
        full = shape if batch is None else (batch, *shape)
        return jnp.asarray(rng.normal(size=full) * scale, dtype)

    return jax.tree_util.tree_map(draw, spec.shapes(), is_leaf=lambda s: isinstance(s, tuple))


def blocks_eigs(K_task, K_null):
    K_task, K_null = np.asarray(K_task, np.float64), np.asarray(K_null, np.float64)
    return (
        np.linalg.eigvalsh(K_task[:3, :3]),
        np.linalg.eigvalsh(K_task[3:, 3:]),
        np.linalg.eigvalsh(K_task),
        np.linalg.eigvalsh(K_null),
    )


def leaf_pairs(a, b):
    return zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ---- construction -------------------------------------------------------------------------


def test_bounds_from_robot_yaml_and_defaults(panda):
    """Bounds are read from robot.yaml; missing keys fall back to DEFAULT_BOUNDS; a zero lower
    bound is floored at 1e-3 · high."""
    p = Parameterization.for_robot(panda)
    assert p.bounds["translational"] == (10.0, 3000.0)
    assert p.bounds["rotational"] == (4.0, 300.0)  # the tuning floor (MIN_ROTATIONAL_...)
    assert Parameterization.for_robot(panda, min_rotational=0.0).bounds["rotational"] == (1, 300)
    assert p.bounds["nullspace"] == pytest.approx((0.1, 100.0))  # 0–100 in robot.yaml
    assert p.bounds["damping_ratio"] == (0.5, 2.0)
    bare = dataclasses.replace(panda, gain_bounds={})
    assert Parameterization.for_robot(bare).bounds == p.bounds
    kuka = dataclasses.replace(panda, gain_bounds={"translational_stiffness_N_per_m": (0, 5000)})
    assert Parameterization.for_robot(kuka).bounds["translational"] == pytest.approx((5.0, 5000.0))
    assert p.num_params() == 26
    assert Parameterization.for_robot(panda, kind="full").num_params() == 62
    assert p.groups == tuning.GROUPS


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_every_theta_gives_spd_gains_in_bounds(specs, kind, dtype, x64):
    """64 random θ (σ = 5, so many saturate) plus θ ≡ ±100: gains pass Gains.validate; diagonal
    entries (diagonal) / eigenvalues of K_t, K_r, K_null (full) within bounds to 1e-5 (float32)
    / 1e-12 (float64) of the bound's high (eigenvalues recomputed by numpy from the matrix);
    ratios within bounds exactly; full K_task's eigenvalues within the documented interval."""
    spec = specs[kind]
    rng = np.random.default_rng(0)
    theta = random_theta(spec, rng, 5.0, dtype, batch=64)
    theta = jax.tree_util.tree_map(
        lambda x: x.at[0].set(100.0).at[1].set(-100.0).at[2].set(0.0), theta
    )
    g = to_gains(spec, theta, batched=True)
    assert g.K_task.dtype == jnp.dtype(dtype)
    tol = 1e-5 if dtype == "float32" else 1e-12
    b = spec.bounds
    lo_t, hi_t = b["translational"]
    lo_r, hi_r = b["rotational"]
    lo_n, hi_n = b["nullspace"]
    c = spec.max_coupling
    for i in range(64):
        gi = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), g)
        gi.validate(spec.n)  # symmetric, K_task SPD, K_null PSD, ratios > 0
        e_t, e_r, e_all, e_n = blocks_eigs(gi.K_task, gi.K_null)
        if kind == "diagonal":
            e_t, e_r, e_n = np.diag(gi.K_task)[:3], np.diag(gi.K_task)[3:], np.diag(gi.K_null)
            assert np.count_nonzero(gi.K_task - np.diag(np.diag(gi.K_task))) == 0
        for e, lo, hi in ((e_t, lo_t, hi_t), (e_r, lo_r, hi_r), (e_n, lo_n, hi_n)):
            assert e.min() >= lo - tol * hi and e.max() <= hi * (1 + tol), (i, e, lo, hi)
        assert e_all.min() >= (1 - c) * min(lo_t, lo_r) - tol * hi_t
        assert e_all.max() <= (1 + c) * max(hi_t, hi_r) * (1 + tol)
        for d, (lo, hi) in ((gi.D_task, b["damping_ratio"]), (gi.D_null, b["null_damping_ratio"])):
            assert d.min() >= lo and d.max() <= hi
    # saturated θ sit exactly on the bounds
    g0 = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), g)
    np.testing.assert_allclose(g0.D_task, 2.0, rtol=tol)
    if kind == "diagonal":
        np.testing.assert_allclose(np.diag(g0.K_task), [hi_t] * 3 + [hi_r] * 3, rtol=tol)
    g1 = jax.tree_util.tree_map(lambda x: np.asarray(x[1]), g)
    np.testing.assert_allclose(g1.D_null, b["null_damping_ratio"][0], rtol=tol)


def test_full_coupling_is_a_contraction(specs, x64):
    """Huge coupling parameters: ‖C‖₂ ≤ ‖C‖_F < max_coupling for C = K_t^-½ K_c K_r^-½, with
    ‖C‖_F → max_coupling (float64, 1e-9)."""
    spec = specs["full"]
    rng = np.random.default_rng(1)
    theta = random_theta(spec, rng, 1.0, "float64", batch=64)  # batch 64: reuses the compile
    theta["task_stiffness"]["coupling"] = theta["task_stiffness"]["coupling"] * 1e3
    g = to_gains(spec, theta, batched=True)
    for K in np.asarray(g.K_task):
        w_t, V_t = np.linalg.eigh(K[:3, :3])
        w_r, V_r = np.linalg.eigh(K[3:, 3:])
        C = (V_t / np.sqrt(w_t)) @ V_t.T @ K[:3, 3:] @ (V_r / np.sqrt(w_r)) @ V_r.T
        fro = np.linalg.norm(C)
        assert np.linalg.norm(C, 2) <= fro < spec.max_coupling
        assert fro > spec.max_coupling - 1e-3


def test_vmap_equals_loop(specs):
    """vmap(to_gains) equals a loop of to_gains (float32, 1e-6 relative)."""
    spec = specs["full"]
    theta = random_theta(spec, np.random.default_rng(2), 1.0, "float32", batch=3)
    batched = to_gains(spec, theta, batched=True)
    for i in range(3):
        one = to_gains(spec, jax.tree_util.tree_map(lambda x, i=i: x[i], theta))
        for a, b in leaf_pairs(one, batched):
            assert rel_err(a, np.asarray(b)[i]) < 1e-6


# ---- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_round_trip_theta_gains_theta(specs, kind, dtype, x64):
    """θ → Gains → θ for 8 random θ (entries within ±2): max |Δθ| ≤ 1e-6 (float32; full 5e-6:
    recovering eigenvectors amplifies rounding by 1 / eigenvalue gap, measured 2.9e-6) and
    ≤ 1e-12 (float64; measured 2e-14). Full: rotation entries scaled by 0.3 so init_theta's
    near-identity eigenvector choice is θ's own (θ is not unique: eigenvector order and signs
    are free, so a larger rotation may come back as a different θ with the same gains — that
    direction is covered by the Gains → θ → Gains test with random eigenvectors)."""
    spec = specs[kind]
    rng = np.random.default_rng(3)
    tol = {"float32": 1e-6 if kind == "diagonal" else 5e-6, "float64": 1e-12}[dtype]
    for _ in range(8):
        theta = random_theta(spec, rng, 0.7, dtype)
        theta = jax.tree_util.tree_map(lambda x: jnp.clip(x, -2.0, 2.0), theta)
        if kind == "full":
            theta["task_stiffness"]["translational_rotation"] *= 0.3
            theta["task_stiffness"]["rotational_rotation"] *= 0.3
            theta["null_stiffness"]["rotation"] *= 0.3
        back = spec.init_theta(to_gains(spec, theta))
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(theta)
        for a, b in leaf_pairs(back, theta):
            assert a.dtype == jnp.dtype(dtype)
            err = np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))
            assert err <= tol, err


def _random_rotation(rng, k):
    Q, R = np.linalg.qr(rng.normal(size=(k, k)))
    return Q * np.sign(np.diag(R))


def _random_gains(spec, rng, kind, dtype):
    b = spec.bounds

    def log_uniform(lo, hi, k):
        lo, hi = lo * 1.05, hi / 1.05  # away from the init margin
        return np.exp(rng.uniform(np.log(lo), np.log(hi), size=k))

    kt = log_uniform(*b["translational"], 3)
    kr = log_uniform(*b["rotational"], 3)
    kn = log_uniform(*b["nullspace"], spec.n)
    if kind == "diagonal":
        K_task, K_null = np.diag(np.concatenate([kt, kr])), np.diag(kn)
    else:
        R_t, R_r, R_n = (_random_rotation(rng, k) for k in (3, 3, spec.n))
        K_t, K_r = (R_t * kt) @ R_t.T, (R_r * kr) @ R_r.T
        C = rng.normal(size=(3, 3))
        C *= 0.3 / np.linalg.norm(C)  # ‖C‖_F = 0.3 < max_coupling = 0.5
        half = lambda R, k: (R * np.sqrt(k)) @ R.T  # noqa: E731
        K_c = half(R_t, kt) @ C @ half(R_r, kr)
        K_task = np.block([[K_t, K_c], [K_c.T, K_r]])
        K_null = (R_n * kn) @ R_n.T
    return nsi_jax.Gains(
        K_task=jnp.asarray(K_task, dtype),
        D_task=jnp.asarray(log_uniform(*b["damping_ratio"], 6), dtype),
        K_null=jnp.asarray(K_null, dtype),
        D_null=jnp.asarray(log_uniform(*b["null_damping_ratio"], spec.n), dtype),
    )


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_round_trip_gains_theta_gains(specs, kind, dtype, x64):
    """Gains → θ → Gains for 8 random in-bound gains (full: random eigenvectors and coupling)
    and the defaults (repeated eigenvalues): relative error per matrix ≤ 1e-5 (float32) /
    1e-11 (float64)."""
    spec = specs[kind]
    rng = np.random.default_rng(4)
    tol = 1e-5 if dtype == "float32" else 1e-11
    cases = [_random_gains(spec, rng, kind, dtype) for _ in range(8)]
    cases.append(nsi_jax.Gains.diagonal(spec.n, dtype=jnp.dtype(dtype)))
    for g in cases:
        back = to_gains(spec, spec.init_theta(g))
        for name in ("K_task", "D_task", "K_null", "D_null"):
            assert rel_err(getattr(back, name), getattr(g, name)) <= tol, name


def test_default_gains_give_zero_rotation_parameters(specs, panda):
    """Isotropic defaults (repeated eigenvalues): the Cayley parameters are exactly 0."""
    theta = specs["full"].init_theta(nsi_jax.Gains.default(panda))
    assert np.all(np.asarray(theta["null_stiffness"]["rotation"]) == 0)
    assert np.all(np.asarray(theta["task_stiffness"]["translational_rotation"]) == 0)
    assert np.all(np.asarray(theta["task_stiffness"]["coupling"]) == 0)


def test_init_theta_clips_strictly_inside(specs):
    """Gains outside the bounds (and on them) map strictly inside: |θ| ≤ logit(1 − INIT_MARGIN)."""
    spec = specs["diagonal"]
    g = nsi_jax.Gains.diagonal(
        7, [1.0, 3000.0, 1e5], 300.0, nullspace=0.0, damping_ratio=5.0, null_damping_ratio=0.3
    )
    theta = spec.init_theta(g)
    limit = np.log((1 - INIT_MARGIN) / INIT_MARGIN) * (1 + 1e-6)
    for x in jax.tree_util.tree_leaves(theta):
        assert np.all(np.abs(np.asarray(x)) <= limit)
    K = np.diag(np.asarray(to_gains(spec, theta).K_task))
    assert 10.0 < K[0] < 10.1 and 2950 < K[1] < 3000.0 and 2950 < K[2] < 3000.0
    with pytest.raises(ConfigError, match=r"K_task\[:3\].*outside the bounds \[10, 3000\]"):
        spec.init_theta(g, clip=False)


# ---- gradients ----------------------------------------------------------------------------


def _objective(spec):
    """A scalar of every gains entry with fixed random weights."""
    rng = np.random.default_rng(5)
    w = [rng.normal(size=s) for s in ((6, 6), (6,), (spec.n, spec.n), (spec.n,))]

    def f(theta):
        g = spec.to_gains(theta)
        K_terms = jnp.sum(w[0] * g.K_task) / 100 + jnp.sum(w[2] * g.K_null) / 10
        return K_terms + jnp.sum(w[1] * g.D_task) + jnp.sum(w[3] * g.D_null)

    return f


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_finite_at_extremes_and_repeated_eigenvalues(specs, kind, panda):
    """float32: the gradient is finite at θ ≡ ±30, ±100 (saturated sigmoids, big Cayley
    parameters) and at init_theta(defaults) (full: all eigenvalues of each block equal)."""
    spec = specs[kind]
    grad = jax.jit(jax.grad(_objective(spec)))
    zeros = random_theta(spec, np.random.default_rng(0), 0.0, "float32")
    points = [
        jax.tree_util.tree_map(lambda x, v=v: x + v, zeros) for v in (-100.0, -30.0, 30.0, 100.0)
    ]
    points.append(spec.init_theta(nsi_jax.Gains.default(panda)))
    for theta in points:
        g = grad(theta)
        for x in jax.tree_util.tree_leaves(g):
            assert np.all(np.isfinite(np.asarray(x)))
    # at the defaults, every group has a nonzero gradient (nothing is stuck)
    for grp in spec.groups:
        assert any(np.any(np.asarray(x) != 0) for x in jax.tree_util.tree_leaves(g[grp])), grp


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_match_finite_differences(specs, kind, panda, x64):
    """float64 check_grads (forward and reverse, central differences, rtol/atol 1e-5) at the
    defaults (repeated eigenvalues) and at a random interior point."""
    spec = specs[kind]
    f = _objective(spec)
    theta0 = spec.init_theta(nsi_jax.Gains.default(panda, dtype=jnp.float64))
    rand = random_theta(spec, np.random.default_rng(6), 0.5, "float64")
    _, unravel = jax.flatten_util.ravel_pytree(theta0)
    g = jax.jit(lambda v: f(unravel(v)))
    for theta in (theta0, rand):
        v = jax.flatten_util.ravel_pytree(theta)[0]
        check_grads(g, (v,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


# ---- freezing -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_frozen_group_gets_zero_gradient_and_keeps_its_gains(panda, kind):
    """Freeze task_stiffness: its gradient is exactly 0, and after an Adam step its θ and K_task
    are bit for bit the initial ones while the free groups moved."""
    spec = Parameterization.for_robot(panda, kind=kind, freeze="task_stiffness")
    assert spec.freeze == {"task_stiffness"}
    assert spec.free_groups == ("task_damping", "null_stiffness", "null_damping")
    g0 = _random_gains(spec, np.random.default_rng(7), kind, "float32")
    theta = spec.init_theta(g0)
    f = _objective(spec)
    grads = jax.jit(jax.grad(f))(theta)
    for x in jax.tree_util.tree_leaves(grads["task_stiffness"]):
        assert np.all(np.asarray(x) == 0)
    opt = adam(0.1)
    updates, _ = opt.update(grads, opt.init(theta))
    new = tuning.apply_updates(theta, updates)
    before, after = to_gains(spec, theta), to_gains(spec, new)
    assert np.asarray(before.K_task).tobytes() == np.asarray(after.K_task).tobytes()
    for a, b in leaf_pairs(new["task_stiffness"], theta["task_stiffness"]):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert not np.allclose(np.asarray(after.D_task), np.asarray(before.D_task))
    assert not np.allclose(np.asarray(after.K_null), np.asarray(before.K_null))


def test_flatten_unflatten_free_groups(panda):
    """flatten holds only the free numbers; unflatten restores them and keeps the frozen ones."""
    spec = Parameterization.for_robot(panda, kind="full", freeze=["null_stiffness"])
    theta = random_theta(spec, np.random.default_rng(8), 1.0, "float32")
    vec = spec.flatten(theta)
    assert vec.shape == (spec.num_params(),) == (62 - 28,)
    back = spec.unflatten(vec + 1.0, theta)
    assert np.array_equal(
        np.asarray(back["null_stiffness"]["rotation"]),
        np.asarray(theta["null_stiffness"]["rotation"]),
    )
    np.testing.assert_allclose(
        np.asarray(back["task_damping"]), np.asarray(theta["task_damping"]) + 1
    )


# ---- errors -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"freeze": list(tuning.GROUPS)}, "freeze: all groups"),
        ({"freeze": "task_stiffness,task_damping,null_stiffness,null_damping"}, "freeze: all"),
        ({"freeze": ["stiffness"]}, r"freeze: unknown group\(s\) \['stiffness'\]"),
        ({"kind": "cholesky"}, "kind: unknown parameterization 'cholesky'"),
        ({"task_damping": "absolute"}, "task_damping: tuning needs a damping-ratio mode"),
        ({"damping_ratio": (0.0, 2.0)}, "damping_ratio: bounds must be"),
        ({"damping_ratio": (2.0, 1.0)}, "damping_ratio: bounds must be"),
        ({"max_coupling": 1.0}, "max_coupling"),
    ],
)
def test_bad_settings_raise_config_error(panda, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        Parameterization.for_robot(panda, **kwargs)


def test_bad_robot_bounds_raise_config_error(panda):
    bad = dataclasses.replace(panda, gain_bounds={"rotational_stiffness_Nm_per_rad": (-1, 300)})
    with pytest.raises(ConfigError, match="rotational_Nm_per_rad: bounds must be"):
        Parameterization.for_robot(bad)


def test_init_theta_errors(specs):
    spec = specs["diagonal"]
    unit = nsi_jax.Gains.diagonal(7, task_damping="unit_mass")
    with pytest.raises(ConfigError, match="task_damping: the gains use damping mode 'unit_mass'"):
        spec.init_theta(unit)
    full = _random_gains(specs["full"], np.random.default_rng(9), "full", "float32")
    with pytest.raises(ConfigError, match="K_task: has off-diagonal entries"):
        spec.init_theta(full)
    with pytest.raises(ConfigError, match="theta: expected a dict with the groups"):
        spec.to_gains({"task_stiffness": jnp.zeros(6)})
    theta = spec.init_theta(nsi_jax.Gains.diagonal(7))
    with pytest.raises(ConfigError, match=r"theta\['null_damping'\]: expected \(7,\)"):
        spec.to_gains({**theta, "null_damping": jnp.zeros(6)})


def test_unit_mass_mode(panda):
    """damping mode is configurable: 'unit_mass' gains round-trip and keep their mode."""
    spec = Parameterization.for_robot(panda, task_damping="unit_mass", null_damping="unit_mass")
    g = nsi_jax.Gains.diagonal(7, task_damping="unit_mass", null_damping="unit_mass")
    back = to_gains(spec, spec.init_theta(g))
    assert back.task_damping == back.null_damping == "unit_mass"
    assert rel_err(back.K_task, g.K_task) < 1e-6


def test_nsi_jax_never_imports_tuning():
    """The package boundary: no nsi_jax source file imports tuning."""
    root = Path(nsi_jax.__file__).resolve().parent
    offenders = [
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if re.search(r"^\s*(from|import)\s+tuning\b", p.read_text(), re.MULTILINE)
    ]
    assert offenders == []


# ---- the limits the robot-side controller enforces; parameters left on a bound -------------


def test_family_tunes_within_the_limits_the_controller_enforces(panda):
    """crisp clamps rotation at variable_max_stiffness.rotational <= 100 Nm/rad; Mayr's
    parameters stop at 2000 N/m and 50 Nm/rad in the null space; franka_ros2 declares no range
    (the robot's gain_bounds apply)."""
    crisp = Parameterization.for_robot(panda, family="crisp").bounds
    assert crisp["rotational"] == (4.0, 100.0) and crisp["translational"] == (10.0, 3000.0)
    mayr = Parameterization.for_robot(panda, family="cartesian_impedance_controller").bounds
    assert mayr["translational"] == (10.0, 2000.0) and mayr["nullspace"][1] == 50.0
    franka = Parameterization.for_robot(panda, family="franka_ros2").bounds
    assert franka["rotational"] == (8.0, 300.0)  # the floor 4 Nm/rad in quaternion units
    canonical = Parameterization.for_robot(panda).bounds
    assert canonical["rotational"] == (4.0, 300.0)


def test_at_bounds_lists_what_sits_on_a_bound(panda):
    from tuning.params import at_bounds

    param = Parameterization.for_robot(panda)
    theta = param.init_theta(nsi_jax.Gains.default(panda))
    assert at_bounds(param, theta) == []
    low = {**theta, "task_stiffness": dict(theta["task_stiffness"])}
    low["task_stiffness"]["rotational"] = jnp.asarray([-9.0, 0.0, 9.0], jnp.float32)
    listed = at_bounds(param, low)
    assert listed == [
        "rotational stiffness x 4 Nm/rad (low bound)",
        "rotational stiffness z 300 Nm/rad (high bound)",
    ]
    frozen = Parameterization.for_robot(panda, freeze=("task_stiffness",))
    assert at_bounds(frozen, low) == []  # a frozen group was not tuned
