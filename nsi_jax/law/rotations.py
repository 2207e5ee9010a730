"""Rotation errors with safe gradients (the task error's orientation part).

All functions take ONE unbatched rotation (batch with ``jax.vmap``) and work in float32 and
float64. Quaternions are ``(w, x, y, z)`` (scalar first), unit norm.

Sign convention (the controller relies on it): both errors are expressed in the world frame
and, for ``R = exp([v]×) R_d`` with a small rotation vector v (world frame),
``rotation_error_axis_angle(R, R_d) ≈ v`` and ``rotation_error_quaternion(R, R_d) ≈ v / 2``.
Hence ``−K e`` rotates R back towards R_d, and ``de/dt ≈ ω_world`` for small errors.

Every square root and division of a norm uses the safe-branch trick (the unsafe branch is
evaluated on a harmless dummy input and discarded by ``jnp.where``), so values AND gradients
are finite at zero error (R = R_d exactly) and near a half-turn.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError

__all__ = [
    "ROTATION_CONVENTIONS",
    "matrix_from_axis_angle",
    "quat_from_matrix",
    "rotation_error",
    "rotation_error_axis_angle",
    "rotation_error_quaternion",
    "skew",
]

ROTATION_CONVENTIONS: tuple[str, ...] = ("axis_angle", "quaternion")


def _small_threshold(dtype: jnp.dtype) -> float:
    """Squared-magnitude threshold under which a Taylor series replaces the exact formula.

    √(machine ε): the dropped series terms are O(x⁴) ≈ ε relative (float32: 3.5e-4,
    float64: 1.5e-8).
    """
    return float(np.sqrt(np.finfo(dtype).eps))


def skew(v: jax.Array) -> jax.Array:
    """Cross-product matrix ``[v]×`` (3, 3) of a vector v (3,): ``[v]× u = v × u``."""
    x, y, z = v[0], v[1], v[2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y]), jnp.stack([z, o, -x]), jnp.stack([-y, x, o])], axis=0)


def matrix_from_axis_angle(v: jax.Array) -> jax.Array:
    """Rotation matrix ``exp([v]×)`` of a rotation vector v = axis·angle (Rodrigues).

    ``R = I + a [v]× + b [v]×²`` with ``a = sin θ / θ``, ``b = (1 − cos θ) / θ²``, θ = |v|;
    Taylor series for θ² below √ε, so value and gradient are finite (and exact) at v = 0.

    Args:
      v: rotation vector (3,) [rad].

    Returns:
      R (3, 3), orthonormal, det +1.
    """
    theta2 = jnp.dot(v, v)
    small = theta2 < _small_threshold(v.dtype)
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, jnp.sin(theta) / theta)
    b = jnp.where(
        small,
        0.5 - theta2 / 24.0 + theta2**2 / 720.0,
        (1.0 - jnp.cos(theta)) / theta2_safe,
    )
    K = skew(v)
    return jnp.eye(3, dtype=v.dtype) + a * K + b * (K @ K)


def quat_from_matrix(R: jax.Array) -> jax.Array:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix, Shepperd's method, w ≥ 0.

    The four candidates ``4w² = 1 + tr R``, ``4x² = 1 + 2R₀₀ − tr R``, ``4y² = 1 + 2R₁₁ − tr R``,
    ``4z² = 1 + 2R₂₂ − tr R`` are formed; the largest (≥ 1 for a rotation) is taken with a
    square root and the other three components from the off-diagonal sums / differences
    divided by it. Non-selected candidates are evaluated on a dummy argument, so value and
    gradient are finite everywhere. The result is normalized (absorbs slight non-orthogonality)
    and its sign chosen so that w ≥ 0 (at w = 0 exactly, either sign is returned).

    Args:
      R: rotation matrix (3, 3).

    Returns:
      q (4,), scalar first.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = jnp.stack([R[0, 0], R[1, 1], R[2, 2]])
    arg = jnp.concatenate([(1.0 + tr)[None], 1.0 + 2.0 * diag - tr])  # (4,) = 4 q_k²
    k = jnp.argmax(arg)
    onehot = jnp.arange(4) == k
    s = 2.0 * jnp.sqrt(jnp.where(onehot, arg, 1.0))  # (4,) = 4 |q_k| for the selected k
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s01, s02, s12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    cands = jnp.stack(
        [
            jnp.stack([s[0] / 4.0, d21 / s[0], d02 / s[0], d10 / s[0]]),
            jnp.stack([d21 / s[1], s[1] / 4.0, s01 / s[1], s02 / s[1]]),
            jnp.stack([d02 / s[2], s01 / s[2], s[2] / 4.0, s12 / s[2]]),
            jnp.stack([d10 / s[3], s02 / s[3], s12 / s[3], s[3] / 4.0]),
        ]
    )  # (4 candidates, 4 components)
    q = jnp.sum(jnp.where(onehot[:, None], cands, 0.0), axis=0)
    q = q / jnp.sqrt(jnp.dot(q, q))  # |q| ≥ 1/2 by construction: safe
    return jnp.where(q[0] < 0.0, -q, q)


def _error_quat(R: jax.Array, R_d: jax.Array) -> jax.Array:
    """Error quaternion of ``R R_dᵀ`` (world frame), w ≥ 0 (the short way)."""
    return quat_from_matrix(R @ R_d.T)


def rotation_error_axis_angle(R: jax.Array, R_d: jax.Array) -> jax.Array:
    """Rotation error ``e = log(R R_dᵀ)`` as a world-frame rotation vector (axis·angle).

    From the error quaternion (w ≥ 0, so the angle θ = 2·atan2(|u|, w) ∈ [0, π]: the short
    way), ``e = θ/|u| · u`` with u its vector part; ``2/w·(1 − |u|²/(3w²))`` replaces θ/|u| for
    |u|² below √ε. Finite value and gradient at zero error, near π and at π (where the axis
    sign is arbitrary, |e| = π). For R = exp([v]×) R_d, e = v for |v| < π.

    Args:
      R: current orientation, world ← end effector, (3, 3).
      R_d: desired orientation, (3, 3).

    Returns:
      e (3,) [rad], |e| ≤ π.
    """
    q = _error_quat(R, R_d)
    w, u = q[0], q[1:]
    s2 = jnp.dot(u, u)
    small = s2 < _small_threshold(q.dtype)
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    w_safe = jnp.where(small, w, 1.0)  # w ≈ 1 where small
    factor = jnp.where(
        small,
        2.0 / w_safe * (1.0 - s2 / (3.0 * w_safe**2)),
        2.0 * jnp.arctan2(s, w) / s,
    )
    return factor * u


def rotation_error_quaternion(R: jax.Array, R_d: jax.Array) -> jax.Array:
    """Franka-convention rotation error: vector part of the error quaternion of ``R R_dᵀ``.

    ``e = sin(θ/2)·axis`` (world frame; w ≥ 0, the short way), the same quantity as
    libfranka's ``-R · vec(q⁻¹ q_d)``. For small angles e ≈ (axis·angle)/2, so a rotational
    stiffness K applied to this error acts like K/2 applied to
    :func:`rotation_error_axis_angle`; the restoring torque saturates at a half-turn.

    Args:
      R: current orientation (3, 3).
      R_d: desired orientation (3, 3).

    Returns:
      e (3,), dimensionless, |e| ≤ 1.
    """
    return _error_quat(R, R_d)[1:]


def rotation_error(R: jax.Array, R_d: jax.Array, convention: str = "axis_angle") -> jax.Array:
    """Rotation error by convention (static): ``"axis_angle"`` (default, [rad]) or
    ``"quaternion"`` (Franka, sin(θ/2)·axis). Shape (3,), world frame."""
    if convention == "axis_angle":
        return rotation_error_axis_angle(R, R_d)
    if convention == "quaternion":
        return rotation_error_quaternion(R, R_d)
    raise ConfigError(
        f"unknown rotation error convention {convention!r}; choose from {ROTATION_CONVENTIONS}"
    )
