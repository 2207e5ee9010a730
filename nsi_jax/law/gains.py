"""Impedance gains: a pytree of stiffness and damping for the task and the null space.

Units: task stiffness rows/cols are ``[x, y, z, rx, ry, rz]`` in the world frame:
translational block [N/m], rotational block [Nm/rad], coupling blocks [N/rad]. Null-space
stiffness [Nm/rad] per joint (N/m for slide joints). Damping is either absolute
([N s/m], [Nm s/rad]) or a damping ratio ξ (dimensionless), by the static ``*_damping`` mode:

* ``"inertia"``: ξ relative to the actual inertia (double diagonalization,
  :mod:`nsi_jax.law.damping`), per step;
  task space with Λ = (J M⁻¹ Jᵀ)⁻¹, null space with the joint inertia M.
* ``"unit_mass"``: ``D = 2 ξ √K`` per axis (the Franka examples' convention).
* ``"absolute"``: ``D_*`` holds the damping matrix itself.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..runtime.tree_data import register_tree_class

if TYPE_CHECKING:
    from ..plant.robot import Robot

DAMPING_MODES = ("inertia", "unit_mass", "absolute")


@register_tree_class  # storable in a program's output tree (its modes are plain strings)
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """Stiffness and damping of the null-space impedance law (a pytree; modes are static).

    Attributes:
      K_task: (6, 6) task stiffness, SPD.
      D_task: (6, 6) absolute damping (mode "absolute") or (6,) damping ratios ξ.
      K_null: (n, n) null-space (joint) stiffness, symmetric PSD.
      D_null: (n, n) absolute damping or (n,) damping ratios ξ.
      task_damping: static mode of ``D_task``: "inertia" | "unit_mass" | "absolute".
      null_damping: static mode of ``D_null``.
    """

    K_task: jax.Array
    D_task: jax.Array
    K_null: jax.Array
    D_null: jax.Array
    task_damping: str = dataclasses.field(default="inertia", metadata={"static": True})
    null_damping: str = dataclasses.field(default="inertia", metadata={"static": True})

    @staticmethod
    def diagonal(
        n: int,
        translational: float | Sequence[float] = 200.0,
        rotational: float | Sequence[float] = 10.0,
        nullspace: float | Sequence[float] = 10.0,
        damping_ratio: float | Sequence[float] = 1.0,
        null_damping_ratio: float | Sequence[float] = 1.0,
        task_damping: str = "inertia",
        null_damping: str = "inertia",
        dtype=jnp.float32,
    ) -> Gains:
        """Diagonal gains from scalars or per-axis lists (3 translational, 3 rotational, n joints).

        Damping values are ratios ξ for modes "inertia"/"unit_mass", and per-axis absolute
        damping for mode "absolute" (then ``damping_ratio`` has 6 entries [N s/m, Nm s/rad]
        and ``null_damping_ratio`` n entries [Nm s/rad]).
        """
        kt = _vec("translational", translational, 3, positive=True)
        kr = _vec("rotational", rotational, 3, positive=True)
        kn = _vec("nullspace", nullspace, n, positive=False)
        dt = _vec("damping_ratio", damping_ratio, 6, positive=True)
        dn = _vec("null_damping_ratio", null_damping_ratio, n, positive=False)
        _mode("task_damping", task_damping)
        _mode("null_damping", null_damping)
        D_task = np.diag(dt) if task_damping == "absolute" else dt
        D_null = np.diag(dn) if null_damping == "absolute" else dn
        return Gains(
            K_task=jnp.asarray(np.diag(np.concatenate([kt, kr])), dtype),
            D_task=jnp.asarray(D_task, dtype),
            K_null=jnp.asarray(np.diag(kn), dtype),
            D_null=jnp.asarray(D_null, dtype),
            task_damping=task_damping,
            null_damping=null_damping,
        )

    @staticmethod
    def default(robot: Robot, dtype=None) -> Gains:
        """Defaults near the franka_ros example: 200 N/m, 10 Nm/rad, null space 10 Nm/rad,
        critically damped (ξ = 1) with respect to the actual inertia."""
        return Gains.diagonal(robot.n, dtype=robot.dtype if dtype is None else dtype)

    def validate(self, n: int) -> Gains:
        """Check shapes, finiteness, symmetry and definiteness on the host; raise ConfigError.

        Returns ``self`` so it can be chained. Not traceable (call it outside ``jit``).
        """
        _mode("task_damping", self.task_damping)
        _mode("null_damping", self.null_damping)
        _spd("K_task", self.K_task, 6, strict=True)
        _spd("K_null", self.K_null, n, strict=False)
        for name, D, k, mode in (
            ("D_task", self.D_task, 6, self.task_damping),
            ("D_null", self.D_null, n, self.null_damping),
        ):
            if mode == "absolute":
                _spd(name, D, k, strict=False)
            else:
                _vec(name, D, k, positive=name == "D_task")
        return self


def _mode(field: str, mode: str) -> None:
    if mode not in DAMPING_MODES:
        raise ConfigError(f"{field}: unknown damping mode {mode!r}; choose one of {DAMPING_MODES}")


def _vec(field: str, value, k: int, positive: bool) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(k, float(v))
    if v.shape != (k,):
        raise ConfigError(f"{field}: expected a scalar or {k} values, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{field}: values must be finite, got {v.tolist()}")
    if positive and np.any(v <= 0):
        raise ConfigError(f"{field}: values must be > 0, got {v.tolist()}")
    if np.any(v < 0):
        raise ConfigError(f"{field}: values must be >= 0, got {v.tolist()}")
    return v


def _spd(field: str, value, k: int, strict: bool) -> None:
    A = np.asarray(value, dtype=np.float64)
    if A.shape != (k, k):
        raise ConfigError(f"{field}: expected a ({k}, {k}) matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ConfigError(f"{field}: values must be finite")
    if not np.allclose(A, A.T, rtol=1e-6, atol=1e-9 * max(1.0, np.abs(A).max())):
        raise ConfigError(f"{field}: matrix must be symmetric")
    w = np.linalg.eigvalsh(0.5 * (A + A.T))
    tol = 1e-12 * max(1.0, np.abs(w).max())
    if (strict and w.min() <= tol) or w.min() < -tol:
        kind = "positive definite" if strict else "positive semi-definite"
        raise ConfigError(f"{field}: matrix must be {kind}; smallest eigenvalue {w.min():.3g}")
