"""Rotation errors and helpers (the task error of nsi_jax.law.controller; finite values and
gradients at zero error and near π). Precision tests in float64 (x64 on inside each test);
tolerances are stated inline."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads


@pytest.fixture(autouse=True)
def _x64():
    """float64 for every test of this module, without switching x64 on for other modules."""
    with jax.enable_x64(True):
        yield


from nsi_jax.law import rotations as ro  # noqa: E402

aa = jax.jit(ro.rotation_error_axis_angle)
qe = jax.jit(ro.rotation_error_quaternion)
expm = jax.jit(ro.matrix_from_axis_angle)
quat = jax.jit(ro.quat_from_matrix)
ERRORS = {"axis_angle": ro.rotation_error_axis_angle, "quaternion": ro.rotation_error_quaternion}


@functools.cache
def derivs(convention: str):
    """One jitted function per convention (shared by tests): e, grad of Σe², jacfwd, jacrev
    wrt R, all at (R, R_d)."""
    f = ERRORS[convention]
    return jax.jit(
        lambda R, Rd: (
            f(R, Rd),
            jax.grad(lambda R: jnp.sum(f(R, Rd) ** 2))(R),
            jax.jacfwd(f)(R, Rd),
            jax.jacrev(f)(R, Rd),
        )
    )


@functools.cache
def rate(convention: str):
    """de/dt along R(t) = exp(t[ω]×) R_d at t = 0, jitted."""
    f = ERRORS[convention]
    return jax.jit(
        lambda w, Rd: jax.jvp(
            lambda t: f(ro.matrix_from_axis_angle(t * w) @ Rd, Rd), (0.0,), (1.0,)
        )[1]
    )


def R_of_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), written out with numpy."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def random_R(seed: int) -> np.ndarray:
    return R_of_quat(np.random.default_rng(seed).standard_normal(4))


def test_known_value_about_x():
    """Rotation about x by 0.3 from the identity and from a generic R_d: e = [0.3, 0, 0]
    (1e-14); quaternion convention sin(0.15)·x (1e-14)."""
    R_d = random_R(0)
    for Rd in (np.eye(3), R_d):
        # world-frame rotation about x applied on the left: R = exp([v]×) R_d
        R = Rx(0.3) @ Rd
        np.testing.assert_allclose(aa(R, Rd), [0.3, 0.0, 0.0], atol=1e-14)
        np.testing.assert_allclose(qe(R, Rd), [np.sin(0.15), 0.0, 0.0], atol=1e-14)


def test_sign_convention_world_frame():
    """For R = exp([v]×) R_d, e = v exactly (1e-12) for |v| < π, and de/dt along
    R(t) = exp(t[ω]×) R_d at t = 0 is ω (1e-10): −K e pushes back, ė ≈ ω_world."""
    rng = np.random.default_rng(1)
    R_d = random_R(2)
    for scale in (1e-6, 1e-3, 0.5, 2.0, 3.0):
        v = rng.standard_normal(3)
        v = scale * v / np.linalg.norm(v)
        R = np.asarray(expm(v)) @ R_d
        np.testing.assert_allclose(aa(R, R_d), v, atol=1e-12, rtol=1e-12)
    w = rng.standard_normal(3)
    np.testing.assert_allclose(rate("axis_angle")(w, R_d), w, atol=1e-10)
    # quaternion convention: half, see rotation_error_quaternion
    np.testing.assert_allclose(rate("quaternion")(w, R_d), w / 2, atol=1e-10)


def test_short_way():
    """A rotation by 3.5 rad about an axis gives |e| = 2π − 3.5 about the opposite axis
    (1e-12); both conventions agree on the direction."""
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R_d = random_R(3)
    R = np.asarray(expm(3.5 * axis)) @ R_d
    e = np.asarray(aa(R, R_d))
    np.testing.assert_allclose(np.linalg.norm(e), 2 * np.pi - 3.5, atol=1e-12)
    np.testing.assert_allclose(e, -(2 * np.pi - 3.5) * axis, atol=1e-12)
    eq = np.asarray(qe(R, R_d))
    np.testing.assert_allclose(eq, -np.sin((2 * np.pi - 3.5) / 2) * axis, atol=1e-12)


@pytest.mark.parametrize("convention", ["axis_angle", "quaternion"])
def test_zero_error_exact_and_finite_gradients(convention):
    """R == R_d: e is exactly 0, jax.grad of Σe² is finite (and 0), and jax.jacfwd/jacrev of e
    wrt R are finite and equal the proper linear map de = c·vee(skew(dR R_dᵀ)), c = 1
    (axis-angle) or ½ (quaternion), to 1e-12; symmetric perturbations do not move e."""
    c = 1.0 if convention == "axis_angle" else 0.5
    rng = np.random.default_rng(5)
    for R_d in (np.eye(3), random_R(4)):
        e, g, Dfwd, Drev = (np.asarray(x) for x in derivs(convention)(R_d, R_d))
        assert np.array_equal(e, np.zeros(3))
        assert np.all(np.isfinite(g)) and np.array_equal(g, np.zeros((3, 3)))
        for D in (Dfwd, Drev):  # (3, 3, 3)
            assert np.all(np.isfinite(D))
            w = rng.standard_normal(3)
            dR = np.cross(w, np.eye(3)).T @ R_d  # [w]× R_d: tangent of exp([tw]×) R_d
            np.testing.assert_allclose(np.einsum("kij,ij->k", D, dR), c * w, atol=1e-12)
            S = rng.standard_normal((3, 3))
            np.testing.assert_allclose(np.einsum("kij,ij->k", D, (S + S.T) @ R_d), 0.0, atol=1e-12)


@pytest.mark.parametrize("convention", ["axis_angle", "quaternion"])
def test_near_pi_finite(convention):
    """Angle π − 1e-4 and exactly π: finite values with the right magnitude (1e-9), finite
    gradients."""
    axis = np.array([0.3, 0.9, -0.2]) / np.linalg.norm([0.3, 0.9, -0.2])
    R_d = random_R(6)
    for angle in (np.pi - 1e-4, np.pi):
        R = np.asarray(expm(angle * axis)) @ R_d
        e, grad, Dfwd, Drev = (np.asarray(x) for x in derivs(convention)(R, R_d))
        expect = angle if convention == "axis_angle" else np.sin(angle / 2)
        np.testing.assert_allclose(np.linalg.norm(e), expect, atol=1e-9)
        # direction: +axis below π, ±axis (arbitrary sign) exactly at π
        proj = e @ axis if angle < np.pi else abs(e @ axis)
        np.testing.assert_allclose(proj, expect, atol=1e-9)
        for x in (grad, Dfwd, Drev):
            assert np.all(np.isfinite(x))


def test_quaternion_convention_is_half_sine():
    """Quaternion error = sin(θ/2)·axis (1e-12); for small θ it is ≈ half the axis-angle error
    (relative difference θ²/24, checked at θ = 1e-2 to 1e-5)."""
    axis = np.array([-0.5, 0.1, 0.8]) / np.linalg.norm([-0.5, 0.1, 0.8])
    R_d = random_R(7)
    for theta in (1e-2, 0.4, 1.5, 3.0):
        R = np.asarray(expm(theta * axis)) @ R_d
        np.testing.assert_allclose(qe(R, R_d), np.sin(theta / 2) * axis, atol=1e-12)
    R = np.asarray(expm(1e-2 * axis)) @ R_d
    np.testing.assert_allclose(qe(R, R_d), 0.5 * np.asarray(aa(R, R_d)), rtol=1e-5)


@pytest.mark.parametrize("convention", ["axis_angle", "quaternion"])
def test_check_grads_generic(convention):
    """First-order fwd and rev derivatives wrt R and R_d against central finite differences
    (jax.test_util float64 defaults) at generic points (angles 0.7 and 2.5, different
    Shepperd branches)."""
    f = jax.jit(ERRORS[convention])
    R_d = random_R(8)
    for v in (np.array([0.4, -0.2, 0.5]), np.array([2.0, 1.0, -1.0]) * 2.5 / np.sqrt(6)):
        R = np.asarray(expm(v)) @ R_d
        check_grads(f, (R, R_d), order=1, modes=("fwd", "rev"))


def test_matrix_from_axis_angle():
    """Rodrigues: orthonormal with det 1, equals the quaternion formula (1e-13), identity and
    finite jacobian [e_k]× at v = 0 (exact), check_grads at a generic vector."""
    rng = np.random.default_rng(9)
    for _ in range(3):
        v = rng.standard_normal(3)
        R = np.asarray(expm(v))
        th = np.linalg.norm(v)
        q = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * v / th])
        np.testing.assert_allclose(R, R_of_quat(q), atol=1e-13)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
    assert np.array_equal(np.asarray(expm(np.zeros(3))), np.eye(3))
    D = np.asarray(jax.jit(jax.jacfwd(ro.matrix_from_axis_angle))(np.zeros(3)))  # (3, 3, 3)
    for k in range(3):
        np.testing.assert_array_equal(D[:, :, k], np.cross(np.eye(3)[k], np.eye(3)).T)
    check_grads(expm, (np.array([0.3, -1.1, 0.7]),), order=1, modes=("fwd", "rev"))


def test_quat_roundtrip_all_branches():
    """quat_from_matrix(R(q)) = ±q with w ≥ 0 (1e-13) for random rotations chosen so that
    each of the four Shepperd branches (w, x, y or z largest) is exercised."""
    rng = np.random.default_rng(10)
    seen = set()
    for k in range(4):
        for _ in range(5):
            q = rng.standard_normal(4) * 0.3
            q[k] = np.sign(rng.standard_normal()) * (1.0 + rng.random())  # component k dominates
            q /= np.linalg.norm(q)
            R = R_of_quat(q)
            tr = np.trace(R)
            branch = int(np.argmax([1 + tr, *(1 + 2 * np.diag(R) - tr)]))
            seen.add(branch)
            qb = np.asarray(quat(R))
            assert qb[0] >= 0.0
            np.testing.assert_allclose(qb, q * np.sign(q[0]), atol=1e-13)
            np.testing.assert_allclose(R_of_quat(qb), R, atol=1e-13)
    assert seen == {0, 1, 2, 3}


def test_dispatch_float32_and_vmap():
    """rotation_error dispatches by convention; float32 in → float32 out; vmap over a batch
    equals the loop (float32 tolerance 1e-5 against float64)."""
    Rs = np.stack([random_R(20 + i) for i in range(4)])
    Rds = np.stack([random_R(30 + i) for i in range(4)])
    for conv in ("axis_angle", "quaternion"):
        batched = jax.jit(jax.vmap(lambda R, Rd, c=conv: ro.rotation_error(R, Rd, c)))(
            Rs.astype(np.float32), Rds.astype(np.float32)
        )
        assert batched.dtype == jnp.float32
        for i in range(4):
            ref = np.asarray(jax.jit(ERRORS[conv])(Rs[i], Rds[i]))
            np.testing.assert_allclose(batched[i], ref, atol=1e-5)
    # float32 at zero error: exact zero, finite gradient and jacobians
    R32 = Rs[0].astype(np.float32)
    for x in derivs("axis_angle")(R32, R32):
        assert x.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(x)))
    assert np.array_equal(np.asarray(aa(R32, R32)), np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="unknown rotation error convention"):
        ro.rotation_error(R32, R32, "euler")
