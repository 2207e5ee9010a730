"""Tracking metrics: per-step accumulation inside the scan, per-episode values, aggregates.

Accumulating inside the simulation keeps memory bounded: nothing per step is stored except
the decimated error envelope. Units in :class:`EpisodeMetrics`: metres, radians, seconds, Nm;
the aggregate table converts to mm and degrees.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..law import linalg as la
from ..runtime.tree_data import register_tree_class

# Where the rate-limit penalty starts, as a share of the limit's largest change per step.
# The steps that reach the limit are the tail of the per-step requests that velocity noise
# drives (near Gaussian; an episode's peak over 1000 steps and 7 joints is ~4 sigma): a knee
# at 0.9, like the torque excess's, weighs a few steps per episode and barely moves a tune;
# at 0.3 it weighs the shoulder of that distribution, and the default tune's episodes at the
# limit fell from 19 % to 1 % (0.5: 6 %).
RATE_LIMIT_KNEE = 0.3


class Accumulator(NamedTuple):
    """Running per-episode sums and maxima (pytree). k = pushes, n = joints."""

    steps: jax.Array  # () valid steps counted
    sum_sq_pos: jax.Array  # () Σ|e_p|² [m²]
    peak_pos: jax.Array  # () max |e_p| [m]
    sum_sq_rot: jax.Array
    peak_rot: jax.Array
    sum_sq_null: jax.Array
    peak_null: jax.Array
    peak_tau: jax.Array  # (n,) max |τ| [Nm]
    peak_tau_rate: jax.Array  # (n,) max |τ̇| [Nm/s]
    saturated_steps: jax.Array  # () steps with any joint at its limit
    sum_sq_tau_rate: jax.Array  # () Σ Σ_j (τ̇_j / τ_max,j)² [1/s²]
    sum_excess: jax.Array  # () Σ Σ_j max(|τ_cmd,j| / τ_max,j − 0.9, 0)² (before clipping)
    sum_rate_excess: jax.Array  # () Σ Σ_j max(|Δτ_req,j| / Δτ_max − 0.9, 0)² (before the limit)
    e_at_onset: jax.Array  # (k,) |e_p| at the onset of push j [m]
    last_exceed: jax.Array  # (k,) last step in push j's window off its onset error by > band


def init(n: int, k: int, dtype=jnp.float32) -> Accumulator:
    z = jnp.zeros((), dtype)
    return Accumulator(
        steps=jnp.zeros((), jnp.int32),
        sum_sq_pos=z,
        peak_pos=z,
        sum_sq_rot=z,
        peak_rot=z,
        sum_sq_null=z,
        peak_null=z,
        peak_tau=jnp.zeros(n, dtype),
        peak_tau_rate=jnp.zeros(n, dtype),
        saturated_steps=jnp.zeros((), jnp.int32),
        sum_sq_tau_rate=z,
        sum_excess=z,
        sum_rate_excess=z,
        e_at_onset=jnp.zeros(k, dtype),
        last_exceed=jnp.full(k, -1, jnp.int32),
    )


def update(
    acc: Accumulator,
    step: jax.Array,
    valid: jax.Array,
    e_pos: jax.Array,
    e_rot: jax.Array,
    e_null: jax.Array,
    tau: jax.Array,
    tau_rate: jax.Array,
    saturated: jax.Array,
    band_m: float,
    window_start: jax.Array,
    window_end: jax.Array,
    tau_commanded: jax.Array | None = None,
    torque_limits: jax.Array | None = None,
    dtau_requested: jax.Array | None = None,
    rate_limit_step_Nm: float | None = None,
) -> Accumulator:
    """Add one control step (ignored where ``valid`` is False). Errors are vectors; the
    settling windows of the pushes are ``[window_start_j, window_end_j)`` in steps. A push has
    settled when |e_p| is back within ``band_m`` of its value at the push onset (so a steady
    offset, e.g. from an unknown payload, does not count as unsettled).

    ``tau_commanded`` (n,): the torque the law asked for before saturation, and
    ``torque_limits`` (n,): for the smooth effort and saturation terms of a tuning loss
    (torque rate relative to the limit, and the squared excess over 90 % of the limit).

    ``dtau_requested`` (n,): the change of the command that reached the robot's rate limiter
    this step (after the controller's own clamp and filter), and ``rate_limit_step_Nm``: the
    limiter's largest change per step [Nm], for a smooth excess over RATE_LIMIT_KNEE of it
    (nonzero as the limiter nears or holds the command back, where the limited command
    itself has no gradient)."""
    v = valid.astype(e_pos.dtype)
    if torque_limits is None:
        sq_rate = excess = jnp.zeros((), e_pos.dtype)
    else:
        rate_rel = tau_rate / torque_limits
        sq_rate = la.dot(rate_rel, rate_rel)
        over = jnp.abs(tau if tau_commanded is None else tau_commanded) / torque_limits - 0.9
        excess = la.vsum(jnp.maximum(over, 0.0) ** 2)
    if dtau_requested is None or rate_limit_step_Nm is None:
        rate_excess = jnp.zeros((), e_pos.dtype)
    else:
        rate_over = jnp.abs(dtau_requested) / rate_limit_step_Nm - RATE_LIMIT_KNEE
        rate_excess = la.vsum(jnp.maximum(rate_over, 0.0) ** 2)
    ep, er, en = (jnp.sqrt(la.dot(x, x) + 1e-30) for x in (e_pos, e_rot, e_null))
    in_window = (step >= window_start) & (step < window_end)
    e_at_onset = jnp.where(step == window_start, ep, acc.e_at_onset)
    exceed = valid & in_window & (jnp.abs(ep - e_at_onset) > band_m)
    return Accumulator(
        steps=acc.steps + valid.astype(jnp.int32),
        sum_sq_pos=acc.sum_sq_pos + v * ep * ep,
        peak_pos=jnp.maximum(acc.peak_pos, v * ep),
        sum_sq_rot=acc.sum_sq_rot + v * er * er,
        peak_rot=jnp.maximum(acc.peak_rot, v * er),
        sum_sq_null=acc.sum_sq_null + v * en * en,
        peak_null=jnp.maximum(acc.peak_null, v * en),
        peak_tau=jnp.maximum(acc.peak_tau, v * jnp.abs(tau)),
        peak_tau_rate=jnp.maximum(acc.peak_tau_rate, v * jnp.abs(tau_rate)),
        saturated_steps=acc.saturated_steps + (valid & saturated).astype(jnp.int32),
        sum_sq_tau_rate=acc.sum_sq_tau_rate + jnp.where(valid, sq_rate, 0.0),
        # a non-finite command reaches the plant only after the delay (then flagged diverged)
        sum_excess=acc.sum_excess + jnp.where(valid & jnp.isfinite(excess), excess, 0.0),
        sum_rate_excess=acc.sum_rate_excess
        + jnp.where(valid & jnp.isfinite(rate_excess), rate_excess, 0.0),
        e_at_onset=e_at_onset,
        last_exceed=jnp.where(exceed, step, acc.last_exceed),
    )


@register_tree_class  # an output of the stored episode programs
class EpisodeMetrics(NamedTuple):
    """Per-episode results (leading batch axis when batched).

    rms_pos_m, peak_pos_m; rms_rot_rad, peak_rot_rad; rms_null_rad, peak_null_rad: tracking
    errors. peak_tau_Nm (n,), peak_tau_rate_Nm_s (n,). saturated_fraction: share of steps with
    any joint saturated. settle_time_s (k,): time from the end of push j until the position
    error stays inside the band (0 if it never left; the window length if it never
    settled); settled (k,) bool. diverged: bool; diverged_step: first bad step (-1 if none).
    rms_tau_rate_rel_s: RMS over steps and joints of τ̇_j / τ_max,j [1/s]. torque_excess: mean
    over steps of Σ_j max(|τ_cmd,j| / τ_max,j − 0.9, 0)², commanded torque before clipping
    (smooth, nonzero while saturated). rate_limit_excess: mean over steps of
    Σ_j max(|Δτ_req,j| / Δτ_max − 0.9, 0)², the change per step the law asked for before the
    torque-rate limit over the limit's largest change (0 without a rate limit; nonzero while
    the limiter holds the command back). completed_fraction: share of the episode's steps that
    were counted (1 unless it diverged).
    """

    rms_pos_m: jax.Array
    peak_pos_m: jax.Array
    rms_rot_rad: jax.Array
    peak_rot_rad: jax.Array
    rms_null_rad: jax.Array
    peak_null_rad: jax.Array
    peak_tau_Nm: jax.Array
    peak_tau_rate_Nm_s: jax.Array
    saturated_fraction: jax.Array
    settle_time_s: jax.Array
    settled: jax.Array
    diverged: jax.Array
    diverged_step: jax.Array
    rms_tau_rate_rel_s: jax.Array
    torque_excess: jax.Array
    rate_limit_excess: jax.Array
    completed_fraction: jax.Array


def finalize(
    acc: Accumulator,
    dt: float,
    push_end: jax.Array,
    window_end: jax.Array,
    diverged: jax.Array,
    diverged_step: jax.Array,
    total_steps: int | None = None,
) -> EpisodeMetrics:
    """Per-episode metrics from an accumulator (one episode); ``total_steps``: the episode's
    length (for ``completed_fraction``)."""
    steps = jnp.maximum(acc.steps, 1).astype(acc.sum_sq_pos.dtype)
    n_joints = acc.peak_tau.shape[-1]
    total = steps if total_steps is None else jnp.asarray(total_steps, steps.dtype)
    settled = acc.last_exceed < window_end - 1
    settle_steps = jnp.where(acc.last_exceed < 0, 0, jnp.maximum(acc.last_exceed + 1 - push_end, 0))
    return EpisodeMetrics(
        rms_pos_m=jnp.sqrt(acc.sum_sq_pos / steps),
        peak_pos_m=acc.peak_pos,
        rms_rot_rad=jnp.sqrt(acc.sum_sq_rot / steps),
        peak_rot_rad=acc.peak_rot,
        rms_null_rad=jnp.sqrt(acc.sum_sq_null / steps),
        peak_null_rad=acc.peak_null,
        peak_tau_Nm=acc.peak_tau,
        peak_tau_rate_Nm_s=acc.peak_tau_rate,
        saturated_fraction=acc.saturated_steps / steps,
        settle_time_s=settle_steps * dt,
        settled=settled & ~diverged,
        diverged=diverged,
        diverged_step=diverged_step,
        rms_tau_rate_rel_s=jnp.sqrt(acc.sum_sq_tau_rate / (steps * n_joints)),
        torque_excess=acc.sum_excess / steps,
        rate_limit_excess=acc.sum_rate_excess / steps,
        completed_fraction=acc.steps.astype(steps.dtype) / total,
    )


# Aggregates (host side, numpy): rows of the summary table, (key, unit scale, unit).
SUMMARY_ROWS = (
    ("rms_pos_m", 1e3, "mm"),
    ("peak_pos_m", 1e3, "mm"),
    ("rms_rot_rad", 180 / np.pi, "deg"),
    ("peak_rot_rad", 180 / np.pi, "deg"),
    ("rms_null_rad", 1.0, "rad"),
    ("peak_null_rad", 1.0, "rad"),
    ("settle_time_s", 1.0, "s"),
    ("peak_tau_Nm", 1.0, "Nm"),
    ("peak_tau_rate_Nm_s", 1.0, "Nm/s"),
    ("saturated_fraction", 100.0, "%"),
)


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "mean": float(np.mean(x)),
        "p95": float(np.percentile(x, 95)),
        "max": float(np.max(x)),
    }


def aggregate(m: EpisodeMetrics) -> dict:
    """Mean, p95 and max of every metric over the episodes that did not diverge (in the units
    of SUMMARY_ROWS), plus counts. Diverged episodes are counted, never averaged."""
    m = jax.tree.map(np.asarray, m)
    ok = ~m.diverged
    out: dict = {
        "episodes": int(m.diverged.shape[0]),
        "diverged": int(m.diverged.sum()),
        "settled_fraction": float(m.settled[ok].mean()) if ok.any() and m.settled.size else 1.0,
        "metrics": {},
    }
    for key, scale, unit in SUMMARY_ROWS:
        x = np.asarray(getattr(m, key))[ok]
        if key == "settle_time_s":
            x = x[np.asarray(m.settled)[ok]] if x.size else x
        elif x.ndim > 1:
            x = x.max(axis=-1)  # worst joint
        out["metrics"][key] = {"unit": unit, **{k: v * scale for k, v in _stats(x).items()}}
    return out
