"""Where a batch of episodes runs: the one-axis device mesh, replicated inputs, the padded and
sharded episode axis.

The engine and the tuner lay every batch out the same way: the episode axis padded to a
multiple of the device count and sharded over an ``("episodes",)`` mesh; what every episode
shares (gains, θ) replicated on every device, so that a program is compiled (and cached) once
for that placement. With several processes the arrays are global
(:mod:`nsi_jax.runtime.distributed`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..runtime import distributed


def episode_mesh(devices=None) -> Mesh | None:
    """The one-axis ("episodes") mesh over ``devices`` (default: all); None for one device."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devices), ("episodes",)) if len(devices) > 1 else None


def replicate(tree, mesh: Mesh | None):
    """``tree`` (e.g. gains, θ) on every device of ``mesh``: one placement whatever device the
    caller's arrays are on, so a program is compiled (and cached) once for it. With several
    processes, global arrays (:func:`nsi_jax.runtime.distributed.replicate`); no mesh: as it is."""
    if mesh is None:
        return tree
    if jax.process_count() > 1:
        return distributed.replicate(tree, mesh)
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


class EpisodeLayout(NamedTuple):
    """How a batch of ``batch`` episodes lies on the devices: ``padded`` episodes (the next
    multiple of the device count; the extra ones are simulated, then dropped or masked out by
    ``valid``) with the episode axis sharded over ``mesh`` (None: one device)."""

    batch: int
    padded: int
    mesh: Mesh | None

    @classmethod
    def over_devices(cls, batch: int, devices=None) -> EpisodeLayout:
        mesh = episode_mesh(devices)
        ndev = 1 if mesh is None else mesh.devices.size
        return cls(batch, -(-batch // ndev) * ndev, mesh)

    @property
    def sharding(self) -> NamedSharding | None:
        return None if self.mesh is None else NamedSharding(self.mesh, PartitionSpec("episodes"))

    def valid(self) -> jax.Array:
        """True for the ``batch`` episodes that count, False for the padding."""
        return jnp.arange(self.padded) < self.batch

    def put(self, episodes):
        """``episodes`` (``padded`` of them) sharded over the mesh."""
        return episodes if self.mesh is None else jax.device_put(episodes, self.sharding)

    def sample(self, sample_fn: Callable, key: jax.Array, start: int = 0):
        """Episodes ``start … start + padded − 1`` drawn by ``sample_fn(key, indices)`` where
        they will run: the indices are sharded over the mesh, and so are the episodes (no
        copy from one device to the others, no resharding program to compile)."""
        idx = self.put(np.arange(start, start + self.padded, dtype=np.int32))
        return self.put(sample_fn(key, idx))
