"""Closed-loop simulation: the episode spec (``episodes``: pushes, payloads, sensing, targets),
what an episode does to the plant and the sensors (``scenario``), one episode's closed loop as
named steps (``loop``), where a batch lies on the devices (``layout``), the batched episode
engine (``engine.simulate``), a single-rollout loop with per-step records (``sim``) and the
per-episode metrics. Imports :mod:`nsi_jax.law`, :mod:`nsi_jax.plant`, :mod:`nsi_jax.runtime`.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__, ("engine", "episodes", "layout", "loop", "metrics", "scenario", "sim")
)
