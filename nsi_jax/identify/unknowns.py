"""What ``identify`` fits, in the episode spec's parameterisation.

The plant is the engine's (:func:`nsi_jax.simulation.scenario.plant_model`): a point-mass
payload at the flange body (mass [kg], centre of mass in the flange frame [m]), a scale on the
model's joint damping per joint, Coulomb friction per joint with the engine's smooth sign
(``F tanh(q̇ / 0.01 rad/s)`` [Nm]), the control delay in steps; plus a constant torque offset
per joint [Nm] (applied = logged + offset), which the spec has no field for.

Each group has a Gaussian prior (mean, std); a frozen group stays at its mean. The fit works
in normalised units z = (x − mean) / std, so that every parameter's prior is N(0, 1).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nsi_jax.errors import ConfigError

from .names import DEFAULT_FREE, GROUPS

NONNEGATIVE = ("payload_mass", "friction", "damping")


@dataclasses.dataclass(frozen=True)
class Unknowns:
    """Which groups are fitted and their priors as (mean, std).

    Attributes:
      free: groups of :data:`GROUPS` fitted; the others stay at their prior mean.
      payload_mass_kg, payload_com_m (each axis), friction_Nm, damping_scale, offset_Nm:
        prior (mean, std) of each group's parameters (per joint for the last three).
      delay_steps: (low, high) delays searched [control steps].
    """

    free: tuple[str, ...] = DEFAULT_FREE
    payload_mass_kg: tuple[float, float] = (0.5, 1.0)
    payload_com_m: tuple[float, float] = (0.0, 0.05)
    friction_Nm: tuple[float, float] = (0.0, 0.5)
    damping_scale: tuple[float, float] = (1.0, 1.0)
    offset_Nm: tuple[float, float] = (0.0, 0.5)
    delay_steps: tuple[int, int] = (0, 2)

    def __post_init__(self):
        unknown = [g for g in self.free if g not in GROUPS]
        if unknown:
            raise ConfigError(f"--free: unknown group(s) {unknown}; groups: {list(GROUPS)}")
        if not self.free:
            raise ConfigError(f"--free: nothing to fit; name at least one of {list(GROUPS)}")
        for name in ("payload_mass_kg", "payload_com_m", "friction_Nm", "damping_scale"):
            mean, std = getattr(self, name)
            if not (np.isfinite(mean) and np.isfinite(std) and std > 0):
                raise ConfigError(
                    f"--prior {name}: expected finite (mean, std > 0), got {[mean, std]}"
                )
        lo, hi = self.delay_steps
        if lo < 0 or hi < lo or hi - lo > 10:
            raise ConfigError(
                f"--delay: expected 0 <= low <= high <= low + 10 steps, got {[lo, hi]}"
            )


@dataclasses.dataclass(frozen=True)
class Layout:
    """The full parameter vector x = [m, c_x, c_y, c_z, F_1..n, s_1..n, o_1..n] of an n-joint
    arm: its names, groups, prior mean and std, lower bounds and which entries are free."""

    names: tuple[str, ...]
    groups: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    lower: np.ndarray
    free: np.ndarray  # indices into x of the fitted entries

    @property
    def size(self) -> int:
        return len(self.names)

    def x_of(self, z: np.ndarray) -> np.ndarray:
        """Physical parameters for the normalised free ones ``z``."""
        x = self.mean.copy()
        x[self.free] += self.std[self.free] * np.asarray(z, np.float64)
        return x

    def z_lower(self) -> np.ndarray:
        """Lower bounds of z (−inf where unbounded)."""
        return ((self.lower - self.mean) / self.std)[self.free]


def layout(unknowns: Unknowns, n: int) -> Layout:
    """The parameter layout of an ``n``-joint arm under ``unknowns``."""
    entries = [("payload_mass", "payload_mass_kg", unknowns.payload_mass_kg)]
    entries += [("payload_com", f"payload_com_{a}_m", unknowns.payload_com_m) for a in "xyz"]
    for group, unit, prior in (
        ("friction", "friction_Nm", unknowns.friction_Nm),
        ("damping", "damping_scale", unknowns.damping_scale),
        ("offset", "offset_Nm", unknowns.offset_Nm),
    ):
        entries += [
            (group, f"{unit.split('_')[0]}_{j + 1}_{unit.split('_', 1)[1]}", prior)
            for j in range(n)
        ]
    groups = tuple(e[0] for e in entries)
    return Layout(
        names=tuple(e[1] for e in entries),
        groups=groups,
        mean=np.array([e[2][0] for e in entries], np.float64),
        std=np.array([e[2][1] for e in entries], np.float64),
        lower=np.array([0.0 if g in NONNEGATIVE else -np.inf for g in groups]),
        free=np.array([i for i, g in enumerate(groups) if g in unknowns.free], np.int64),
    )


def split(x, n: int):
    """(payload mass, payload com (3,), friction (n,), damping scale (n,), offset (n,)) of x."""
    return x[0], x[1:4], x[4 : 4 + n], x[4 + n : 4 + 2 * n], x[4 + 2 * n : 4 + 3 * n]
