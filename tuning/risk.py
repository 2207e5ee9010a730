"""Aggregation of per-episode losses into one objective: the mean, or CVaR_α.

``CVaR_α`` (conditional value at risk, here the empirical "expected shortfall" of the loss) is
the mean of the worst α fraction of the episodes: with B episodes, the mean of the
``k = ceil(α B)`` largest losses. Minimizing it tunes for the worst payloads, delays and pushes
instead of the average ones; ``cvar:1`` is the mean.

The gradient of CVaR with respect to the losses is ``1/k`` on the k selected episodes and 0
elsewhere (a subgradient: with ties at the k-th largest loss, exactly k of the tied episodes are
selected, so the gradient stays finite and sums to 1).
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Real
from typing import TYPE_CHECKING

from nsi_jax.errors import ConfigError

if TYPE_CHECKING:
    import jax

RISK_KINDS = ("mean", "cvar")

# Relative slack in ceil(α B): α B computed in floating point can land a hair above an integer
# (0.3 · 10 = 3.0000000000000004 in float64, 3.0000001 in float32), which must still give 3.
_CEIL_SLACK = 1e-6


@dataclasses.dataclass(frozen=True)
class Risk:
    """A risk measure over episodes (static, hashable).

    Attributes:
      kind: "mean" or "cvar".
      alpha: fraction α ∈ (0, 1] of worst episodes averaged by "cvar" (1.0 for "mean").
    """

    kind: str = "mean"
    alpha: float = 1.0

    def __post_init__(self):
        if self.kind not in RISK_KINDS:
            raise ConfigError(f"risk: unknown kind {self.kind!r}; choose one of {RISK_KINDS}")
        a = self.alpha
        if not (isinstance(a, Real) and math.isfinite(a) and 0.0 < a <= 1.0):
            raise ConfigError(
                f"risk: CVaR fraction α must be in (0, 1], got {a!r}; "
                "e.g. 'cvar:0.1' averages the worst 10 % of episodes"
            )
        if self.kind == "mean" and a != 1.0:
            raise ConfigError(f"risk: 'mean' takes no fraction (got alpha={a!r}); use 'cvar:{a}'")

    def __str__(self) -> str:
        return "mean" if self.kind == "mean" else f"cvar:{self.alpha:g}"

    def count(self, n: int) -> int:
        """Number of episodes averaged out of ``n``: ``n`` for "mean", ``max(1, ceil(α n))``."""
        if self.kind == "mean":
            return n
        return min(n, max(1, math.ceil(self.alpha * n * (1.0 - _CEIL_SLACK))))


def parse_risk(text: str | Risk) -> Risk:
    """Parse ``"mean"`` or ``"cvar:α"`` (0 < α ≤ 1, e.g. ``"cvar:0.1"``) into a :class:`Risk`.

    Raises:
      ConfigError: anything else, with a message naming the field ``risk`` and the fix.
    """
    if isinstance(text, Risk):
        return text
    usage = "use 'mean' or 'cvar:α' with 0 < α ≤ 1, e.g. 'cvar:0.1' (the worst 10 % of episodes)"
    if not isinstance(text, str):
        raise ConfigError(f"risk: expected a string, got {type(text).__name__}; {usage}")
    s = text.strip().lower()
    if s == "mean":
        return Risk("mean", 1.0)
    kind, sep, value = s.partition(":")
    if kind.strip() != "cvar" or not sep:
        raise ConfigError(f"risk: unknown risk measure {text!r}; {usage}")
    try:
        alpha = float(value)
    except ValueError:
        msg = f"risk: {text!r}: the CVaR fraction {value!r} is not a number; {usage}"
        raise ConfigError(msg) from None
    if not (math.isfinite(alpha) and 0.0 < alpha <= 1.0):
        raise ConfigError(f"risk: {text!r}: the CVaR fraction must be in (0, 1]; {usage}")
    return Risk("cvar", alpha)


def aggregate(losses: jax.Array, risk: str | Risk = "mean", valid: jax.Array | None = None):
    """One objective value from per-episode losses.

    Args:
      losses: (B,) per-episode losses (any units; larger is worse).
      risk: "mean", "cvar:α" or a :class:`Risk`.
      valid: optional (B,) bool, False for episodes to leave out (padding). Left-out episodes
        get an exactly zero gradient and never enter the value, even when their loss is NaN or
        inf; CVaR then uses ``k = ceil(α · n_valid)``. (A NaN *inside* the loss function can
        still poison its own gradient through ``0 · NaN``: sanitize there with a safe ``where``.)

    Returns:
      () the mean of the losses, or the mean of the k largest (valid) losses. NaN when no
      episode is valid.
    """
    import jax  # here, not at the top: parse_risk must work before jax is imported (CLI checks)
    import jax.numpy as jnp

    risk = parse_risk(risk)
    losses = jnp.asarray(losses)
    if losses.ndim != 1:
        raise ConfigError(f"losses: expected shape (B,), got {losses.shape}")
    B = losses.shape[0]
    if valid is None:
        if risk.kind == "mean" or risk.count(B) == B:
            return jnp.mean(losses)
        top, _ = jax.lax.top_k(losses, risk.count(B))
        return jnp.mean(top)

    valid = jnp.asarray(valid, bool)
    if valid.shape != (B,):
        raise ConfigError(f"valid: expected shape ({B},) like losses, got {valid.shape}")
    safe = jnp.where(valid, losses, 0.0)
    n = jnp.sum(valid).astype(losses.dtype)
    if risk.kind == "mean":
        return jnp.where(n > 0, jnp.sum(safe) / jnp.maximum(n, 1.0), jnp.nan)
    # Rank valid episodes first, worst first; weight 1/k on the first k ranks.
    k = jnp.clip(jnp.ceil(risk.alpha * n * (1.0 - _CEIL_SLACK)), 1.0, jnp.maximum(n, 1.0))
    order = jnp.argsort(jnp.where(valid, -safe, jnp.inf), stable=True)
    ranked = safe[order]
    weights = jnp.where(jnp.arange(B) < k, 1.0, 0.0).astype(losses.dtype) / k
    value = jnp.sum(weights * ranked)
    return jnp.where(n > 0, value, jnp.nan)
