"""Closed-loop simulation: the episode spec (pushes, payloads, sensing, targets), the batched
episode engine (``engine.simulate``), a single-rollout loop and the per-episode metrics.
Imports :mod:`nsi_jax.law`, :mod:`nsi_jax.plant`, :mod:`nsi_jax.runtime`.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__, ("engine", "episodes", "layout", "loop", "metrics", "scenario", "sim")
)
