"""How nsi_jax jits the programs it runs: :func:`program_jit` and its XLA options.

A leaf module (it imports only jax): the episode, sampler and gradient programs are jitted
with it, and :mod:`nsi_jax.runtime.program_cache` compiles their serialized copies with the same
:data:`COMPILER_OPTIONS`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax

# XLA options of every nsi_jax program; the jitted function (``program_jit``) and its
# serialized copy (nsi_jax.runtime.program_cache) compile alike, so results do not depend on the
# cache
# folder.
# XLA's while-loop-invariant code motion is off: it hoists loop-invariant work out of the time
# scans, and once a per-episode invariant (the held pose, a push's parameters) meets MJX's
# kinematics in the step, the hoisting leaves XLA fusing MJX's quaternion chains into many
# consumers, each recomputing them (fused instructions per step 11.9k -> 20.4k). Measured on a
# 2-core machine, 1024 episodes x 200 steps, 2 CPU devices: the closed loop 276k -> 397-404k
# env-steps/s (raw ``mjx.step`` 493k, unchanged); the tuning gradient unchanged (0.491 vs
# 0.497 s at 64 x 300, in one process). Results move by float32 rounding (XLA fuses
# differently).
COMPILER_OPTIONS: dict[str, str] = {"xla_disable_hlo_passes": "while-loop-invariant-code-motion"}


def program_jit(fn: Callable) -> Callable:
    """``jax.jit`` with :data:`COMPILER_OPTIONS`: how nsi_jax jits the programs it runs
    (a :class:`~nsi_jax.runtime.program_cache.CachedProgram` compiles its serialized copy with the
    same
    options and exports ``fn`` itself, so no other jit argument would reach the copy: none is
    taken)."""
    return jax.jit(fn, compiler_options=COMPILER_OPTIONS)
