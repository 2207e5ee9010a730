"""Adam (Kingma & Ba, 2015) in plain ``jax.numpy``, shaped like optax.

    opt = adam(1e-2)                       # or adam(cosine_decay(1e-2, 500, 0.1))
    state = opt.init(params)
    updates, state = opt.update(grads, state, params)
    params = apply_updates(params, updates)

One update, for every leaf, with t = ``state.count + 1`` (the number of updates including this
one) and α = ``learning_rate(state.count)`` (a schedule sees 0 at the first step)::

    g   ← g · min(1, c / ‖g‖)              (optional global-norm clipping, ‖·‖ over all leaves)
    m   ← β₁ m + (1 − β₁) g
    v   ← β₂ v + (1 − β₂) g²
    Δθ  = −α · (m / (1 − β₁ᵗ)) / (√(v / (1 − β₂ᵗ)) + ε)

(Algorithm 1 of the paper, with ε added to the bias-corrected √v̂ as written there and in optax.)
``params`` and ``grads`` may be any pytree of floating arrays (dicts, NamedTuples, dataclasses);
the moments have the same structure and dtypes. Nothing here is jitted: jit the step at your edge.
A leaf whose gradient is always exactly zero (a frozen group) gets exactly zero updates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from numbers import Real
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from nsi_jax.errors import ConfigError

PyTree = Any
Schedule = Callable[[jax.Array], jax.Array]
"""A learning-rate schedule: step count (int array, 0 at the first update) → learning rate."""


class AdamState(NamedTuple):
    """Adam's state (a pytree; save it leaf by leaf with numpy and restore it bit for bit).

    Attributes:
      count: () int32, the number of updates applied so far.
      mu: first moments m, same structure and dtypes as the parameters.
      nu: second moments v, same structure and dtypes as the parameters.
    """

    count: jax.Array
    mu: PyTree
    nu: PyTree


class Optimizer(NamedTuple):
    """An optax-style gradient transformation: a pair of pure functions.

    Attributes:
      init: ``init(params) -> AdamState`` (zero moments, count 0).
      update: ``update(grads, state, params=None) -> (updates, state)``; add ``updates`` to the
        parameters with :func:`apply_updates`. ``params`` is accepted for optax compatibility and
        not used.
    """

    init: Callable[[PyTree], AdamState]
    update: Callable[..., tuple[PyTree, AdamState]]


def global_norm(tree: PyTree) -> jax.Array:
    """``√(Σ_leaves Σ x²)``: the Euclidean norm of all leaves together, a () array.

    (Not differentiable at 0, like any norm; :func:`clip_by_global_norm` is.)
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.zeros(())
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves))


def clip_by_global_norm(tree: PyTree, max_norm: float) -> PyTree:
    """Scale ``tree`` by ``min(1, max_norm / global_norm(tree))`` (unchanged when the norm is 0).

    Differentiable and NaN-free at a zero gradient (the safe-``where`` trick on the norm).
    """
    sq = sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree))
    big = sq > max_norm * max_norm
    scale = jnp.where(big, max_norm / jnp.sqrt(jnp.where(big, sq, 1.0)), 1.0)
    return jax.tree_util.tree_map(lambda x: (x * scale.astype(x.dtype)).astype(x.dtype), tree)


def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """``params + updates`` leaf by leaf, keeping each parameter's dtype."""
    return jax.tree_util.tree_map(lambda p, u: (p + u).astype(p.dtype), params, updates)


def constant(value: float) -> Schedule:
    """The schedule ``α(t) = value``."""
    _positive("learning_rate", value)
    return lambda count: jnp.asarray(value)


def cosine_decay(init_value: float, decay_steps: int, final_fraction: float = 0.0) -> Schedule:
    """Cosine decay from ``init_value`` at step 0 to ``final_fraction · init_value`` at
    ``decay_steps``, constant after: ``α(t) = α₀ (f + (1 − f) · ½ (1 + cos(π min(t, T) / T)))``.
    """
    _positive("init_value", init_value)
    _steps("decay_steps", decay_steps, minimum=1)
    _fraction("final_fraction", final_fraction)

    def schedule(count):
        t = jnp.minimum(_as_float(count), float(decay_steps)) / float(decay_steps)
        cosine = 0.5 * (1.0 + jnp.cos(math.pi * t))
        return init_value * (final_fraction + (1.0 - final_fraction) * cosine)

    return schedule


def warmup_cosine(
    peak_value: float,
    warmup_steps: int,
    total_steps: int,
    init_fraction: float = 0.0,
    final_fraction: float = 0.0,
) -> Schedule:
    """Linear warm-up from ``init_fraction · peak_value`` (step 0) to ``peak_value`` (step
    ``warmup_steps``), then cosine decay to ``final_fraction · peak_value`` at ``total_steps``
    (warm-up included, as in optax's ``warmup_cosine_decay_schedule``), constant after.
    """
    _positive("peak_value", peak_value)
    _steps("warmup_steps", warmup_steps, minimum=0)
    _steps("total_steps", total_steps, minimum=warmup_steps + 1)
    _fraction("init_fraction", init_fraction)
    _fraction("final_fraction", final_fraction)
    decay = cosine_decay(peak_value, total_steps - warmup_steps, final_fraction)

    def schedule(count):
        t = _as_float(count)
        ramp = init_fraction + (1.0 - init_fraction) * t / max(warmup_steps, 1)
        return jnp.where(t < warmup_steps, peak_value * ramp, decay(t - warmup_steps))

    return schedule


def adam(
    learning_rate: float | Schedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    clip_global_norm: float | None = None,
) -> Optimizer:
    """Adam with optional global-norm gradient clipping and a learning-rate schedule.

    Args:
      learning_rate: a step size α > 0 (in θ units per step), or a schedule ``count -> α``
        (see :func:`constant`, :func:`cosine_decay`, :func:`warmup_cosine`).
      b1, b2: exponential decay rates of the moment estimates, in [0, 1).
      eps: ε > 0 added to √v̂ (same units as the gradient).
      clip_global_norm: if given (> 0), gradients are first scaled to at most this global norm.

    Raises:
      ConfigError: a hyper-parameter out of range (the message names it).
    """
    if callable(learning_rate):
        schedule = learning_rate
    else:
        schedule = constant(float(learning_rate))
    for name, b in (("b1", b1), ("b2", b2)):
        if not (isinstance(b, Real) and 0.0 <= b < 1.0):
            raise ConfigError(f"{name}: must be in [0, 1), got {b!r} (Adam's default: 0.9 / 0.999)")
    _positive("eps", eps)
    if clip_global_norm is not None:
        _positive("clip_global_norm", clip_global_norm)

    def init(params: PyTree) -> AdamState:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return AdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=zeros)

    def update(grads: PyTree, state: AdamState, params: PyTree = None) -> tuple[PyTree, AdamState]:
        del params
        if clip_global_norm is not None:
            grads = clip_by_global_norm(grads, clip_global_norm)
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1.0 - b2) * (g * g), state.nu, grads)
        count = state.count + 1
        lr = schedule(state.count)

        def step(m, v):
            t = count.astype(m.dtype)
            m_hat = m / (1.0 - jnp.power(jnp.asarray(b1, m.dtype), t))
            v_hat = v / (1.0 - jnp.power(jnp.asarray(b2, m.dtype), t))
            return (-lr.astype(m.dtype) * m_hat / (jnp.sqrt(v_hat) + eps)).astype(m.dtype)

        updates = jax.tree_util.tree_map(step, mu, nu)
        return updates, AdamState(count=count, mu=mu, nu=nu)

    return Optimizer(init=init, update=update)


def _as_float(count) -> jax.Array:
    """The step count in the default float dtype (float64 under x64, else float32)."""
    return jnp.asarray(count).astype(jnp.result_type(float))


def _positive(field: str, value: float) -> None:
    if not (isinstance(value, Real) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{field}: must be a finite number > 0, got {value!r}")


def _fraction(field: str, value: float) -> None:
    if not (isinstance(value, Real) and 0.0 <= value <= 1.0):
        raise ConfigError(f"{field}: must be in [0, 1], got {value!r}")


def _steps(field: str, value: int, minimum: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        raise ConfigError(f"{field}: must be an integer >= {minimum}, got {value!r}")
