"""Unconstrained parameters θ ⇄ physical :class:`nsi_jax.Gains`, SPD and in bounds by construction.

θ is a dict of arrays, one entry per *group* (``task_stiffness``, ``task_damping``,
``null_stiffness``, ``null_damping``), so a checkpoint of θ reads as what it tunes. Every real θ
maps to valid gains: a gradient step can never leave the robot's gain bounds or lose definiteness.

Bounded scalars (stiffnesses, stiffness eigenvalues, damping ratios) use a sigmoid in log space,

    k(θ) = exp(log lo + (log hi − log lo) · σ(θ)),     σ(θ) = 1 / (1 + e^−θ),

so a unit step in θ is a relative change of the gain (scale-free across N/m and Nm/rad), and
lo ≤ k ≤ hi holds for every θ (the result is also clipped to [lo, hi] against rounding at
saturated σ). Bounds come from ``robot.gain_bounds`` (``robot.yaml``); a missing key falls back to
:data:`DEFAULT_BOUNDS` (the Franka built-in Cartesian impedance limits and the franka_ros
null-space range). A lower bound of 0 (allowed robot-side: "stiffness off") is replaced by
``floor_fraction · high`` (default 1e-3: 5 N/m for the iiwa's 0–5000 N/m, 0.1 Nm/rad for a 0–100
null space), because a log map cannot reach 0 and K_task must stay positive definite. Damping
ratios ξ (modes "inertia" and "unit_mass" of ``Gains``) lie in ``damping_ratio`` /
``null_damping_ratio``, default (0.5, 2.0): robot.yaml has no damping bound keys.

Parameterizations (``kind``):

* ``"diagonal"`` (default): K_task = diag(k_x, k_y, k_z, k_rx, k_ry, k_rz), K_null = diag(k_1..k_n),
  per-axis ratios ξ (6,) and (n,): 12 + 2n numbers (26 for a 7-DOF arm). Guarantee: every
  diagonal entry within its bound.
* ``"full"``: full SPD K_task and K_null plus the same ratios: 21 + n(n+1)/2 + 6 + n numbers (62
  for n = 7). Each stiffness block is ``K = Q diag(λ) Qᵀ`` with bounded eigenvalues λ and
  ``Q = exp(S)`` for a skew S (upper-triangle entries in θ, softly bounded by
  :data:`MAX_SKEW_NORM`), computed by scaling and squaring from matrix products only: no LAPACK
  call, no eigendecomposition, so values and gradients are finite at repeated eigenvalues.
  K_task is built from its translational block K_t (3×3, N/m), rotational block K_r (3×3, Nm/rad)
  and the coupling ``K_c = K_t^½ C K_r^½`` with a contraction ``C = c_max · A / √(1 + ‖A‖²_F)``.
  Guarantees, for every θ (to rounding): the eigenvalues of K_t, K_r and K_null lie within their
  bounds (hence so do their diagonal entries); ``‖C‖₂ ≤ ‖C‖_F < c_max = max_coupling`` (default
  0.5) < 1, so K_task is SPD with
  ``λ(K_task) ∈ [(1 − c_max) λ_min(K_t ⊕ K_r), (1 + c_max) λ_max(K_t ⊕ K_r)]``. The eigenvalues
  of K_task as a whole are *not* held to the per-block bounds (its blocks have different
  units). Every SPD K_null and every block pair K_t, K_r in bounds is reachable; a coupling with
  ``‖C‖_F ≥ c_max`` is scaled back by :meth:`Parameterization.init_theta`.

Robot-side families (``family``, with kind "diagonal"): θ restricted to what the robot-side
controller's gain file holds, damping as factors on 2√K ("unit_mass"), so that the tuned gains
export without conversion and are simulated with ``nsi_jax.files.families.family_config``:

* ``"franka_ros2"``: one translational, one rotational and one null-space stiffness (3 numbers);
  damping fixed at 2√K (``task_damping`` and ``null_damping`` are empty groups).
* ``"crisp"``: per-axis stiffness (6), per-axis damping factors (6), one null-space stiffness
  and one null-space damping factor (14 numbers; crisp writes the damping as absolute values).
* ``"cartesian_impedance_controller"``: the same 14 numbers, damping factors within the
  package's parameter bounds [0, 1] (the upper ratio bound is capped at 1).

Freezing: groups named in ``freeze`` go through ``jax.lax.stop_gradient`` inside
:meth:`Parameterization.to_gains`, so they keep the value of θ (normally from ``init_theta``) and
their gradient is exactly zero; Adam then leaves them exactly unchanged (zero moments, zero
update). :meth:`Parameterization.flatten` / :meth:`~Parameterization.unflatten` give the free
numbers as one vector for black-box optimizers.

``to_gains`` is traceable (jit / vmap / grad); ``init_theta`` runs on the host (numpy float64).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from numbers import Real
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from nsi_jax.errors import ConfigError
from nsi_jax.law.gains import Gains

if TYPE_CHECKING:
    from nsi_jax.plant.robot import Robot

Theta = dict[str, Any]
"""θ: ``{group: array or dict of arrays}`` (see :meth:`Parameterization.shapes`)."""

GROUPS = ("task_stiffness", "task_damping", "null_stiffness", "null_damping")
KINDS = ("diagonal", "full")
RATIO_MODES = ("inertia", "unit_mass")

DEFAULT_BOUNDS: Mapping[str, tuple[float, float]] = {
    "translational_stiffness_N_per_m": (10.0, 3000.0),
    "rotational_stiffness_Nm_per_rad": (1.0, 300.0),
    "nullspace_stiffness_Nm_per_rad": (0.0, 100.0),
}
"""Used for a ``gain_bounds`` key that the robot does not give (Franka's limits)."""

MIN_ROTATIONAL_STIFFNESS_NM_PER_RAD = 4.0
"""Floor of the tuned rotational stiffness [Nm/rad, on the axis-angle error] where the robot's
bound is lower: a 1 kg tool whose centre of mass sits 10 cm off the flange axis (~1 Nm) tilts
the hand by at most 0.25 rad (14°) at 4 Nm/rad, where 1 Nm/rad would let it droop by about a
radian; every shipped default lies above it (franka_ros2's 10 in its quaternion units is 5).
The 1 s hold episodes excite rotation little, so without a floor a tune can lower it to the
bound at almost no cost in the loss. ``for_robot(min_rotational=...)`` changes it (0: the
robot's bound); exports are not held to it."""

DEFAULT_DAMPING_RATIO = (0.5, 2.0)
"""Default range of the damping ratios ξ (task and null space): from half of critical
damping (an overshoot of 16 % on a step, the least a practitioner puts on a real arm) to twice
critical."""

MAX_SKEW_NORM = 10.0
"""R: soft bound ‖S‖_F < R on the skew generator of the eigenvector rotations ``Q = exp(S)``.
Every rotation has a principal logarithm with ‖S‖_F ≤ π √(k − k mod 2) (7.7 for k = 7), so all of
SO(k) is reachable; the bound lets a fixed number of squarings compute exp(S) for every θ."""

_EXP_SQUARINGS = 6  # ‖S / 2⁶‖_F < 10 / 64 = 0.16
_EXP_DEGREE = 10  # Taylor truncation 0.16¹¹ / 11! ~ 4e-17

INIT_MARGIN = 1e-3
"""``init_theta`` keeps σ(θ) in [INIT_MARGIN, 1 − INIT_MARGIN]: strictly inside the bounds, with
|θ| ≤ 6.9 (a gain exactly at a bound is moved inside by INIT_MARGIN of its log range)."""


@dataclasses.dataclass(frozen=True)
class Parameterization:
    """Static description of θ (hashable; close over it in ``jit``). Build with :meth:`for_robot`.

    Attributes:
      n: number of joints.
      kind: "diagonal" or "full" (module docstring).
      freeze: names of frozen groups (a subset of :data:`GROUPS`; a comma-separated string is
        accepted); at least one group must stay free.
      translational_N_per_m, rotational_Nm_per_rad, nullspace_Nm_per_rad: (low, high) bounds of
        the stiffness (eigen)values as the robot gives them; a low of 0 is raised to
        ``floor_fraction · high`` (see :attr:`bounds`).
      damping_ratio, null_damping_ratio: (low, high) of the ratios ξ, low > 0.
      task_damping, null_damping: the ``Gains`` damping modes produced: "inertia" (default) or
        "unit_mass" (absolute damping has no robot-side bounds to tune within).
      max_coupling: c_max ∈ [0, 1), bound on the translational–rotational coupling of the
        "full" K_task (0: block-diagonal K_task).
      floor_fraction: the fraction of ``high`` that replaces a zero lower bound, in (0, 1).
    """

    n: int
    kind: str = "diagonal"
    freeze: frozenset[str] = frozenset()
    translational_N_per_m: tuple[float, float] = DEFAULT_BOUNDS["translational_stiffness_N_per_m"]
    rotational_Nm_per_rad: tuple[float, float] = DEFAULT_BOUNDS["rotational_stiffness_Nm_per_rad"]
    nullspace_Nm_per_rad: tuple[float, float] = DEFAULT_BOUNDS["nullspace_stiffness_Nm_per_rad"]
    damping_ratio: tuple[float, float] = DEFAULT_DAMPING_RATIO
    null_damping_ratio: tuple[float, float] = DEFAULT_DAMPING_RATIO
    task_damping: str = "inertia"
    null_damping: str = "inertia"
    max_coupling: float = 0.5
    floor_fraction: float = 1e-3
    family: str | None = None

    def __post_init__(self):
        if not (isinstance(self.n, int) and self.n >= 1):
            raise ConfigError(f"n: number of joints must be a positive integer, got {self.n!r}")
        if self.kind not in KINDS:
            raise ConfigError(f"kind: unknown parameterization {self.kind!r}; choose from {KINDS}")
        freeze = self.freeze
        if isinstance(freeze, str):
            freeze = [s.strip() for s in freeze.split(",") if s.strip()]
        freeze = frozenset(freeze)
        unknown = sorted(freeze - set(GROUPS))
        if unknown:
            raise ConfigError(f"freeze: unknown group(s) {unknown}; groups are {list(GROUPS)}")
        if freeze == set(GROUPS):
            raise ConfigError(
                f"freeze: all groups {list(GROUPS)} are frozen, nothing is left to tune; "
                "leave at least one group out of freeze"
            )
        object.__setattr__(self, "freeze", freeze)
        if not (isinstance(self.floor_fraction, Real) and 0 < self.floor_fraction < 1):
            raise ConfigError(f"floor_fraction: must be in (0, 1), got {self.floor_fraction!r}")
        for field in ("translational_N_per_m", "rotational_Nm_per_rad", "nullspace_Nm_per_rad"):
            object.__setattr__(self, field, _pair(field, getattr(self, field), zero_ok=True))
        for field in ("damping_ratio", "null_damping_ratio"):
            object.__setattr__(self, field, _pair(field, getattr(self, field), zero_ok=False))
        for field in ("task_damping", "null_damping"):
            mode = getattr(self, field)
            if mode not in RATIO_MODES:
                raise ConfigError(
                    f"{field}: tuning needs a damping-ratio mode, one of {RATIO_MODES}; got "
                    f"{mode!r} (absolute damping has no robot-side bounds to tune within)"
                )
        c = self.max_coupling
        if not (isinstance(c, Real) and 0.0 <= c < 1.0):
            raise ConfigError(f"max_coupling: must be in [0, 1), got {c!r}")
        if self.family is not None:
            from nsi_jax.files.families import FAMILIES

            if self.family not in FAMILIES:
                raise ConfigError(
                    f"family: unknown robot-side controller {self.family!r}; choose one of "
                    f"{FAMILIES}"
                )
            if self.kind != "diagonal":
                raise ConfigError(
                    f"kind: family {self.family!r} holds diagonal gains; use kind='diagonal'"
                )
            for field in ("task_damping", "null_damping"):
                if getattr(self, field) != "unit_mass":
                    raise ConfigError(
                        f"{field}: family {self.family!r} damps with factors on 2√K; use "
                        f"{field}='unit_mass'"
                    )
            if self.family == "cartesian_impedance_controller":
                for field in ("damping_ratio", "null_damping_ratio"):
                    hi = getattr(self, field)[1]
                    if hi > 1.0:
                        raise ConfigError(
                            f"{field}: cartesian_impedance_controller bounds its damping "
                            f"factors to [0, 1]; got high {hi:g} (for_robot caps it)"
                        )

    @staticmethod
    def for_robot(
        robot: Robot,
        kind: str = "diagonal",
        freeze: Iterable[str] | str = (),
        damping_ratio: tuple[float, float] = DEFAULT_DAMPING_RATIO,
        null_damping_ratio: tuple[float, float] = DEFAULT_DAMPING_RATIO,
        task_damping: str = "inertia",
        null_damping: str = "inertia",
        max_coupling: float = 0.5,
        floor_fraction: float = 1e-3,
        family: str | None = None,
        min_rotational: float = MIN_ROTATIONAL_STIFFNESS_NM_PER_RAD,
    ) -> Parameterization:
        """The parameterization of ``robot``'s gains within ``robot.gain_bounds``.

        Missing bound keys use :data:`DEFAULT_BOUNDS`. Raises ConfigError naming the field.
        With ``family``, the damping modes are "unit_mass" (the family's factors on 2√K) and,
        for cartesian_impedance_controller, the ratio bounds are capped at 1. The rotational
        stiffness is tuned from ``min_rotational`` [Nm/rad on the axis-angle error; in
        franka_ros2's quaternion convention twice that] where the bound is lower.
        """
        b = {**DEFAULT_BOUNDS, **dict(robot.gain_bounds)}
        if family is not None:
            b.update(_family_bounds(robot, family))
        lo, hi = b["rotational_stiffness_Nm_per_rad"]
        floor = min_rotational * (2.0 if family == "franka_ros2" else 1.0)
        if 0 <= lo < floor < hi:  # (invalid bounds are refused below, as given)
            b["rotational_stiffness_Nm_per_rad"] = (floor, hi)
        if family is not None:
            task_damping = null_damping = "unit_mass"
            if family == "cartesian_impedance_controller":
                damping_ratio = _capped(damping_ratio, 1.0)
                null_damping_ratio = _capped(null_damping_ratio, 1.0)
        return Parameterization(
            n=int(robot.n),
            kind=kind,
            freeze=freeze if isinstance(freeze, str) else frozenset(freeze),
            translational_N_per_m=b["translational_stiffness_N_per_m"],
            rotational_Nm_per_rad=b["rotational_stiffness_Nm_per_rad"],
            nullspace_Nm_per_rad=b["nullspace_stiffness_Nm_per_rad"],
            damping_ratio=damping_ratio,
            null_damping_ratio=null_damping_ratio,
            task_damping=task_damping,
            null_damping=null_damping,
            max_coupling=max_coupling,
            floor_fraction=floor_fraction,
            family=family,
        )

    # ---- static structure -------------------------------------------------------------------

    @property
    def groups(self) -> tuple[str, ...]:
        """All group names, in θ's order: :data:`GROUPS`."""
        return GROUPS

    @property
    def free_groups(self) -> tuple[str, ...]:
        """The groups that are tuned (not frozen), in :data:`GROUPS` order."""
        return tuple(g for g in GROUPS if g not in self.freeze)

    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        """Effective (low, high) of every bounded quantity, low > 0 (zero lows floored).

        Keys: "translational", "rotational", "nullspace" (stiffness), "damping_ratio",
        "null_damping_ratio".
        """

        def floored(lh):
            lo, hi = lh
            return (lo if lo > 0 else self.floor_fraction * hi, hi)

        return {
            "translational": floored(self.translational_N_per_m),
            "rotational": floored(self.rotational_Nm_per_rad),
            "nullspace": floored(self.nullspace_Nm_per_rad),
            "damping_ratio": self.damping_ratio,
            "null_damping_ratio": self.null_damping_ratio,
        }

    def shapes(self) -> dict[str, Any]:
        """θ's structure: ``{group: shape tuple or {name: shape tuple}}``.

        diagonal: task_stiffness {translational (3,), rotational (3,)}, task_damping (6,),
        null_stiffness (n,), null_damping (n,).
        full: task_stiffness {translational (3,), translational_rotation (3,), rotational (3,),
        rotational_rotation (3,), coupling (3, 3)}, null_stiffness {eigenvalues (n,),
        rotation (n(n−1)/2,)}; damping as in diagonal. Eigenvalue and stiffness entries are
        logits of the bounded map, rotations the upper-triangle entries of the skew generator.
        """
        n = self.n
        if self.family == "franka_ros2":
            task = {"translational": (1,), "rotational": (1,)}
            return {"task_stiffness": task, "task_damping": (0,), "null_stiffness": (1,),
                    "null_damping": (0,)}  # fmt: skip
        if self.family is not None:  # crisp, cartesian_impedance_controller
            task = {"translational": (3,), "rotational": (3,)}
            return {"task_stiffness": task, "task_damping": (6,), "null_stiffness": (1,),
                    "null_damping": (1,)}  # fmt: skip
        if self.kind == "diagonal":
            task = {"translational": (3,), "rotational": (3,)}
            null: Any = (n,)
        else:
            task = {
                "translational": (3,),
                "translational_rotation": (3,),
                "rotational": (3,),
                "rotational_rotation": (3,),
                "coupling": (3, 3),
            }
            null = {"eigenvalues": (n,), "rotation": (n * (n - 1) // 2,)}
        return {
            "task_stiffness": task,
            "task_damping": (6,),
            "null_stiffness": null,
            "null_damping": (n,),
        }

    def num_params(self, free_only: bool = True) -> int:
        """Number of scalars in θ (only the free groups' by default)."""
        sizes = {g: sum(math.prod(s) for s in _shape_leaves(self.shapes()[g])) for g in GROUPS}
        return sum(sizes[g] for g in (self.free_groups if free_only else GROUPS))

    # ---- θ → gains (traceable) --------------------------------------------------------------

    def to_gains(self, theta: Theta) -> Gains:
        """Physical gains from θ: SPD and within the bounds for every θ (traceable).

        Returns Gains with K_task (6, 6) [N/m, Nm/rad], K_null (n, n) [Nm/rad], D_task (6,) and
        D_null (n,) damping ratios, modes ``task_damping`` / ``null_damping``. Frozen groups
        are wrapped in ``stop_gradient``. Batch with ``vmap`` over θ.
        """
        self._check_theta(theta)
        stop = jax.lax.stop_gradient
        theta = {
            g: jax.tree_util.tree_map(stop, theta[g]) if g in self.freeze else theta[g]
            for g in GROUPS
        }
        b = self.bounds
        ts, ns = theta["task_stiffness"], theta["null_stiffness"]
        if self.kind == "diagonal":
            # families: scalars broadcast to their axes / joints (shapes())
            k_t = jnp.broadcast_to(_bounded(ts["translational"], *b["translational"]), (3,))
            k_r = jnp.broadcast_to(_bounded(ts["rotational"], *b["rotational"]), (3,))
            K_task = jnp.diag(jnp.concatenate([k_t, k_r]))
            K_null = jnp.diag(jnp.broadcast_to(_bounded(ns, *b["nullspace"]), (self.n,)))
        else:
            K_task = self._full_task(ts)
            K_null = _eig_matrix(
                _bounded(ns["eigenvalues"], *b["nullspace"]), _rotation(ns["rotation"], self.n)
            )
        return Gains(
            K_task=K_task,
            D_task=_ratios(theta["task_damping"], b["damping_ratio"], 6, K_task.dtype),
            K_null=K_null,
            D_null=_ratios(theta["null_damping"], b["null_damping_ratio"], self.n, K_task.dtype),
            task_damping=self.task_damping,
            null_damping=self.null_damping,
        )

    def _full_task(self, ts: Mapping[str, jax.Array]) -> jax.Array:
        b = self.bounds
        lam_t = _bounded(ts["translational"], *b["translational"])
        lam_r = _bounded(ts["rotational"], *b["rotational"])
        Q_t = _rotation(ts["translational_rotation"], 3)
        Q_r = _rotation(ts["rotational_rotation"], 3)
        K_t = _eig_matrix(lam_t, Q_t)
        K_r = _eig_matrix(lam_r, Q_r)
        A = ts["coupling"]
        C = self.max_coupling * A / jnp.sqrt(1.0 + jnp.sum(A * A))
        K_c = _eig_matrix(jnp.sqrt(lam_t), Q_t) @ C @ _eig_matrix(jnp.sqrt(lam_r), Q_r)
        return jnp.block([[K_t, K_c], [K_c.T, K_r]])

    def _check_theta(self, theta: Theta) -> None:
        if not isinstance(theta, Mapping) or set(theta) != set(GROUPS):
            got = sorted(theta) if isinstance(theta, Mapping) else type(theta).__name__
            raise ConfigError(f"theta: expected a dict with the groups {list(GROUPS)}, got {got}")
        want = self.shapes()
        for g in GROUPS:
            w = want[g]
            t = theta[g]
            if isinstance(w, dict):
                ok = isinstance(t, Mapping) and set(t) == set(w)
                ok = ok and all(tuple(jnp.shape(t[k])) == w[k] for k in w)
            else:
                ok = not isinstance(t, Mapping) and tuple(jnp.shape(t)) == w
            if not ok:
                raise ConfigError(
                    f"theta[{g!r}]: expected {w} for kind {self.kind!r} with n = {self.n}, got "
                    f"{jax.tree_util.tree_map(jnp.shape, t)}; build θ with init_theta"
                )

    # ---- gains → θ (host) -------------------------------------------------------------------

    def init_theta(self, gains: Gains, clip: bool = True, dtype: Any = None) -> Theta:
        """θ whose gains are ``gains`` (the inverse of :meth:`to_gains`), computed on the host.

        Args:
          gains: valid Gains (checked with ``gains.validate``) in this parameterization's damping
            modes, D_task (6,) and D_null (n,) ratios. For "diagonal", K_task and K_null must be
            diagonal (off-diagonal entries above 1e-6 of the largest raise ConfigError).
          clip: values outside the bounds (or within ``INIT_MARGIN`` of them) are moved strictly
            inside; with ``clip=False`` a value outside its bound raises ConfigError instead.
          dtype: dtype of θ; default that of ``gains.K_task``.

        Returns:
          θ with ``to_gains(θ) == gains`` up to rounding, wherever the gains are inside the
          bounds (for "full": and the coupling within ``max_coupling``).
        """
        _check_mode("task_damping", gains.task_damping, self.task_damping)
        _check_mode("null_damping", gains.null_damping, self.null_damping)
        gains.validate(self.n)
        eps = float(np.finfo(gains.K_task.dtype).eps)  # rounding of the given gains
        dtype = jnp.dtype(gains.K_task.dtype if dtype is None else dtype)
        K_task = np.asarray(gains.K_task, np.float64)
        K_null = np.asarray(gains.K_null, np.float64)
        K_task, K_null = 0.5 * (K_task + K_task.T), 0.5 * (K_null + K_null.T)
        b = self.bounds
        if self.family is not None:
            return self._family_theta(gains, K_task, K_null, clip, dtype)
        if self.kind == "diagonal":
            for name, K in (("K_task", K_task), ("K_null", K_null)):
                off = np.abs(K - np.diag(np.diag(K))).max()
                if off > 1e-6 * max(np.abs(K).max(), 1e-300):
                    raise ConfigError(
                        f"{name}: has off-diagonal entries (max |K_ij| = {off:.3g}) that the "
                        "'diagonal' parameterization cannot represent; use kind='full'"
                    )
            d = np.diag(K_task)
            task = {
                "translational": _unbounded(d[:3], *b["translational"], "K_task[:3]", clip),
                "rotational": _unbounded(d[3:], *b["rotational"], "K_task[3:]", clip),
            }
            null: Any = _unbounded(np.diag(K_null), *b["nullspace"], "K_null", clip)
        else:
            task = self._full_task_inverse(K_task, clip, eps)
            w, Q = _eig_near_identity(K_null, eps)
            null = {
                "eigenvalues": _unbounded(w, *b["nullspace"], "K_null eigenvalues", clip),
                "rotation": _rotation_inverse(Q),
            }
        theta = {
            "task_stiffness": task,
            "task_damping": _unbounded(
                np.asarray(gains.D_task, np.float64), *b["damping_ratio"], "D_task", clip
            ),
            "null_stiffness": null,
            "null_damping": _unbounded(
                np.asarray(gains.D_null, np.float64), *b["null_damping_ratio"], "D_null", clip
            ),
        }
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), theta)

    def _family_theta(self, gains: Gains, K_task, K_null, clip: bool, dtype) -> Theta:
        """θ of a family parameterization: gains the family cannot hold exactly (per
        ``nsi_jax.files.families.family_gains_check``) raise with ``clip=False`` and are otherwise
        projected onto it (the mean over the axes / joints that share one number)."""
        from nsi_jax.files.families import family_gains_check

        issues = family_gains_check(self.family, gains)
        if issues and not clip:
            raise ConfigError(
                f"gains: family {self.family!r} cannot hold them: {'; '.join(issues)}; "
                "pass clip=True to project them onto the family's parameters"
            )
        b = self.bounds
        d = np.diag(K_task)
        zt = np.asarray(gains.D_task, np.float64)
        zn = np.asarray(gains.D_null, np.float64)
        kn = np.array([np.diag(K_null).mean()])
        null_stiffness = _unbounded(kn, *b["nullspace"], "K_null", clip)
        if self.family == "franka_ros2":
            kt, kr = d[:3].mean()[None], d[3:].mean()[None]
            task = {
                "translational": _unbounded(kt, *b["translational"], "K_task[:3]", clip),
                "rotational": _unbounded(kr, *b["rotational"], "K_task[3:]", clip),
            }
            task_damping, null_damping = np.zeros(0), np.zeros(0)
        else:
            task = {
                "translational": _unbounded(d[:3], *b["translational"], "K_task[:3]", clip),
                "rotational": _unbounded(d[3:], *b["rotational"], "K_task[3:]", clip),
            }
            task_damping = _unbounded(zt, *b["damping_ratio"], "D_task", clip)
            null_damping = _unbounded(
                np.array([zn.mean()]), *b["null_damping_ratio"], "D_null", clip
            )
        theta = {
            "task_stiffness": task,
            "task_damping": task_damping,
            "null_stiffness": null_stiffness,
            "null_damping": null_damping,
        }
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), theta)

    def _full_task_inverse(self, K: np.ndarray, clip: bool, eps: float) -> dict[str, np.ndarray]:
        b = self.bounds
        K_t, K_r, K_c = K[:3, :3], K[3:, 3:], K[:3, 3:]
        w_t, Q_t = _eig_near_identity(K_t, eps)
        w_r, Q_r = _eig_near_identity(K_r, eps)
        # C = K_t^-½ K_c K_r^-½, from the given (unclipped) blocks: the normalized coupling.
        C = (Q_t / np.sqrt(w_t)) @ Q_t.T @ K_c @ (Q_r / np.sqrt(w_r)) @ Q_r.T
        if self.max_coupling == 0.0:
            if np.abs(C).max() > 1e-9 and not clip:
                raise ConfigError(
                    "K_task: has translational-rotational coupling but max_coupling = 0"
                )
            A = np.zeros((3, 3))
        else:
            u = C / self.max_coupling
            f = float(np.sqrt(np.sum(u * u)))
            if f >= 1.0 and not clip:
                raise ConfigError(
                    f"K_task: translational-rotational coupling ‖K_t^-½ K_c K_r^-½‖_F = "
                    f"{f * self.max_coupling:.3g} is not below max_coupling = "
                    f"{self.max_coupling}; raise max_coupling (< 1) or pass clip=True"
                )
            f_max = 1.0 - INIT_MARGIN
            if f > f_max:
                u, f = u * (f_max / f), f_max
            A = u / np.sqrt(1.0 - f * f)
        return {
            "translational": _unbounded(w_t, *b["translational"], "K_task translational", clip),
            "translational_rotation": _rotation_inverse(Q_t),
            "rotational": _unbounded(w_r, *b["rotational"], "K_task rotational", clip),
            "rotational_rotation": _rotation_inverse(Q_r),
            "coupling": A,
        }

    # ---- flat vectors of the free numbers (for black-box optimizers) ------------------------

    def flatten(self, theta: Theta) -> jax.Array:
        """The free groups of θ as one vector (``num_params()``,), in :data:`GROUPS` order."""
        vec, _ = ravel_pytree({g: theta[g] for g in self.free_groups})
        return vec

    def unflatten(self, vec: jax.Array, like: Theta) -> Theta:
        """θ with the free groups read from ``vec`` (as :meth:`flatten` wrote them) and the
        frozen groups taken from ``like``."""
        _, unravel = ravel_pytree({g: like[g] for g in self.free_groups})
        free = unravel(vec)
        return {g: free[g] if g in free else like[g] for g in GROUPS}


# ---- maps -------------------------------------------------------------------------------------


def _bounded(theta: jax.Array, low: float, high: float) -> jax.Array:
    """``exp(log lo + (log hi − log lo) σ(θ))`` clipped to [lo, hi]; finite value and gradient
    for every finite θ (the gradient → 0 as |θ| → ∞)."""
    log_lo = math.log(low)
    span = math.log(high) - log_lo
    return jnp.clip(jnp.exp(log_lo + span * jax.nn.sigmoid(theta)), low, high)


def _unbounded(
    value: np.ndarray, low: float, high: float, field: str, clip: bool = True
) -> np.ndarray:
    """Inverse of :func:`_bounded` (float64 numpy), σ kept in [INIT_MARGIN, 1 − INIT_MARGIN]."""
    value = np.asarray(value, np.float64)
    if not clip:
        bad = (value < low) | (value > high)
        if np.any(bad):
            raise ConfigError(
                f"{field}: value(s) {value[bad].tolist()} outside the bounds [{low:g}, {high:g}]; "
                "change the gains or the robot's gain_bounds, or pass clip=True"
            )
    span = math.log(high) - math.log(low)
    if span == 0.0:
        return np.zeros_like(value)
    s = (np.log(np.maximum(value, 1e-300)) - math.log(low)) / span
    s = np.clip(s, INIT_MARGIN, 1.0 - INIT_MARGIN)
    return np.log(s) - np.log1p(-s)


def _ratios(theta: jax.Array, bounds: tuple[float, float], k: int, dtype) -> jax.Array:
    """Damping ratios (k,) from θ (k,), a scalar θ (1,) broadcast, or an empty θ (0,): the
    fixed ratio 1 (damping 2√K, franka_ros2)."""
    if theta.shape == (0,):
        return jnp.ones((k,), dtype)
    return jnp.broadcast_to(_bounded(theta, *bounds), (k,))


def _family_bounds(robot: Robot, family: str) -> dict[str, tuple[float, float]]:
    """The stiffness bounds a family's controller *runs* (its declared ranges and clamps, e.g.
    crisp's rotational clamp maximum 100 Nm/rad, Mayr's 2000 N/m), within the robot's
    gain_bounds; missing robot keys fall back to :data:`DEFAULT_BOUNDS` first."""
    import dataclasses as dc

    from nsi_jax.robot_formats import FAMILIES, format_module

    if family not in FAMILIES:
        return {}  # refused by name in Parameterization's own checks
    robot_b = {**DEFAULT_BOUNDS, **dict(robot.gain_bounds)}
    eff = format_module(family).stiffness_limits(dc.replace(robot, gain_bounds=robot_b))
    keys = {
        "translational": "translational_stiffness_N_per_m",
        "rotational": "rotational_stiffness_Nm_per_rad",
        "nullspace": "nullspace_stiffness_Nm_per_rad",
    }
    return {keys[k]: eff[k][0] for k in keys}


def at_bounds(param: Parameterization, theta: Theta, margin: float = 0.01) -> list[str]:
    """The free tuned numbers that sit on a bound: within ``margin`` of the log range from
    it (σ(θ) < margin or > 1 − margin), e.g. ``"rotational stiffness 1 Nm/rad (low bound)"``.

    A tune that ends on a bound traded that quantity away (or wanted more than the bounds
    allow): the summary and gains.yaml list these so the trade is visible.
    """
    b = param.bounds
    what = {
        ("task_stiffness", "translational"): ("translational stiffness", "translational", "N/m"),
        ("task_stiffness", "rotational"): ("rotational stiffness", "rotational", "Nm/rad"),
        ("task_stiffness", "eigenvalues"): ("task stiffness", None, ""),
        ("null_stiffness", None): ("null-space stiffness", "nullspace", "Nm/rad"),
        ("null_stiffness", "eigenvalues"): ("null-space stiffness", "nullspace", "Nm/rad"),
        ("task_damping", None): ("task damping ratio", "damping_ratio", ""),
        ("null_damping", None): ("null-space damping ratio", "null_damping_ratio", ""),
    }
    axes = {3: ("x", "y", "z"), 6: ("x", "y", "z", "rx", "ry", "rz")}
    out: list[str] = []
    for group in param.free_groups:
        leaves = theta[group] if isinstance(theta[group], Mapping) else {None: theta[group]}
        for name, leaf in leaves.items():
            if (group, name) not in what:
                continue  # rotations and couplings: not bounded quantities
            label, key, unit = what[(group, name)]
            if key is None:
                continue
            x = np.asarray(leaf, np.float64).reshape(-1)
            if x.size == 0:
                continue
            sig = 1.0 / (1.0 + np.exp(-x))
            lo, hi = b[key]
            for i, sv in enumerate(sig):
                if margin <= sv <= 1.0 - margin:
                    continue
                side, v = ("low", lo) if sv < margin else ("high", hi)
                idx = axes.get(x.size, ())
                tag = (
                    f" {idx[i]}"
                    if x.size > 1 and i < len(idx)
                    else (f" {i + 1}" if x.size > 1 else "")
                )
                out.append(f"{label}{tag} {v:.4g}{(' ' + unit) if unit else ''} ({side} bound)")
    return out


def _capped(pair: tuple[float, float], high: float) -> tuple[float, float]:
    lo, hi = pair
    return (min(lo, high), min(hi, high))


def _rotation(v: jax.Array, k: int) -> jax.Array:
    """Rotation ``Q = exp(S) ∈ SO(k)`` from the unconstrained v (k(k−1)/2,) (traceable).

    v fills the upper triangle of a skew ``W = U − Uᵀ`` (row-major), softly bounded to
    ``S = W · R / √(R² + ‖W‖²_F)`` with R = :data:`MAX_SKEW_NORM` (S ≈ W near 0). The
    exponential is scaling and squaring with static sizes: a degree-10 Taylor polynomial of
    ``S / 2⁶`` (‖·‖ ≤ 0.16: truncation ~1e-17) squared 6 times, then one Newton–Schulz step
    ``Q ← Q (3I − QᵀQ) / 2`` that restores orthogonality to the dtype's rounding. Matrix
    products only: no LAPACK call, no eigendecomposition, small compiled programs for grad.
    """
    iu = np.triu_indices(k, 1)
    U = jnp.zeros((k, k), v.dtype).at[iu].set(v)
    W = U - U.T
    S = W * (MAX_SKEW_NORM / jnp.sqrt(MAX_SKEW_NORM**2 + jnp.sum(W * W)))
    X = S / 2.0**_EXP_SQUARINGS
    eye = jnp.eye(k, dtype=v.dtype)
    # Horner, I + X (I + X/2 (I + X/3 (...))), and the squarings as scans: small programs.
    inv_d = jnp.asarray([1.0 / d for d in range(_EXP_DEGREE, 0, -1)], v.dtype)
    Q, _ = jax.lax.scan(lambda Q, c: (eye + c * (X @ Q), None), eye, inv_d)
    Q, _ = jax.lax.scan(lambda Q, _: (Q @ Q, None), Q, None, length=_EXP_SQUARINGS)
    return Q @ (1.5 * eye - 0.5 * (Q.T @ Q))


def _rotation_inverse(Q: np.ndarray) -> np.ndarray:
    """v with ``_rotation(v) = Q`` for Q ∈ SO(k) without eigenvalue −1 (host, float64).

    ``S = log Q`` (principal logarithm; scipy, a dependency of jax), then the soft bound undone:
    ``W = S · R / √(R² − ‖S‖²_F)``. Principal logarithms have ‖S‖_F ≤ π √(k − k mod 2) (7.7 for
    k = 7), below R = 10; a larger one is scaled back to ``(1 − INIT_MARGIN) R``.
    """
    import scipy.linalg

    k = Q.shape[0]
    S = np.real(scipy.linalg.logm(Q))
    S = 0.5 * (S - S.T)
    f = float(np.sqrt(np.sum(S * S)))
    f_max = (1.0 - INIT_MARGIN) * MAX_SKEW_NORM
    if f > f_max:
        S, f = S * (f_max / f), f_max
    W = S * (MAX_SKEW_NORM / np.sqrt(MAX_SKEW_NORM**2 - f * f))
    return W[np.triu_indices(k, 1)]


def _eig_matrix(lam: jax.Array, Q: jax.Array) -> jax.Array:
    """``Q diag(λ) Qᵀ`` (k, k), exactly symmetric."""
    K = (Q * lam[None, :]) @ Q.T
    return 0.5 * (K + K.T)


def _eig_near_identity(K: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition ``K = Q diag(w) Qᵀ`` with Q ∈ SO(k) chosen close to I (numpy).

    The eigenvectors' order, signs, and (for eigenvalues equal to ``64 eps`` relative) their
    basis inside each eigenspace are free; choosing Q near I keeps log Q small
    (S = 0 for a diagonal K) and the inverse well conditioned.
    """
    k = K.shape[0]
    w, V = np.linalg.eigh(0.5 * (K + K.T))
    # Greedy assignment of eigenvector columns to coordinate axes by the largest |V_ij|.
    A = np.abs(V)
    col_of_axis = np.full(k, -1)
    for _ in range(k):
        i, j = np.unravel_index(np.argmax(A), A.shape)
        col_of_axis[i] = j
        A[i, :] = -1.0
        A[:, j] = -1.0
    w, V = w[col_of_axis], V[:, col_of_axis]
    # Inside a cluster of equal eigenvalues: the basis of that eigenspace closest to the axes.
    tol = 64.0 * eps * max(np.abs(w).max(), 1e-300)
    done = np.zeros(k, bool)
    for a in range(k):
        if done[a]:
            continue
        members = np.flatnonzero(~done & (np.abs(w - w[a]) <= tol))
        done[members] = True
        if len(members) > 1:
            U = V[:, members]
            X, _, Yt = np.linalg.svd(U[members, :].T)  # Uᵀ E with E = I[:, members]
            V[:, members] = U @ (X @ Yt)
            w[members] = w[members].mean()
    V = V * np.where(np.diag(V) < 0, -1.0, 1.0)
    if np.linalg.det(V) < 0:
        m = int(np.argmin(np.abs(np.diag(V))))
        V[:, m] = -V[:, m]
    return w, V


def _check_mode(field: str, got: str, want: str) -> None:
    if got != want:
        raise ConfigError(
            f"{field}: the gains use damping mode {got!r} but the parameterization produces "
            f"{want!r}; build it with {field}={got!r} (a ratio mode) or convert the gains"
        )


def _pair(field: str, value: Any, zero_ok: bool) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{field}: expected (low, high), got {value!r}") from None
    low_ok = lo >= 0 if zero_ok else lo > 0
    if not (math.isfinite(lo) and math.isfinite(hi) and low_ok and hi > 0 and lo <= hi):
        rule = "0 <= low <= high, high > 0" if zero_ok else "0 < low <= high"
        raise ConfigError(f"{field}: bounds must be finite with {rule}, got {value!r}")
    return (lo, hi)


def _shape_leaves(shape: Any) -> list[tuple[int, ...]]:
    return list(shape.values()) if isinstance(shape, dict) else [shape]
