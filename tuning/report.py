"""What ``nsi-jax tune`` writes: held-out before/after summaries, the table, the plots."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from nsi_jax.files.report import blank_figure
from nsi_jax.files.report import save_png as save_png
from nsi_jax.simulation import metrics as metrics_lib

# (key in the summary, label, unit)
SUMMARY_ROWS = (
    ("loss", "held-out loss", ""),
    ("rms_pos_mm", "position error, RMS (mean)", "mm"),
    ("peak_pos_mm", "position error, peak (max)", "mm"),
    ("rms_rot_deg", "rotation error, RMS (mean)", "deg"),
    ("peak_rot_deg", "rotation error, peak (max)", "deg"),
    ("rms_null_rad", "null-space error, RMS (mean)", "rad"),
    ("settle_time_s", "settling time (mean)", "s"),
    ("saturated_pct", "steps at a torque limit (mean)", "%"),
    ("diverged", "diverged episodes", ""),
)


def summary(loss: float, m: metrics_lib.EpisodeMetrics) -> dict[str, Any]:
    """Held-out figures of one gain set (units in the key names)."""
    agg = metrics_lib.aggregate(m)
    a = agg["metrics"]
    return {
        "loss": float(loss),
        "rms_pos_mm": a["rms_pos_m"]["mean"],
        "peak_pos_mm": a["peak_pos_m"]["max"],
        "rms_rot_deg": a["rms_rot_rad"]["mean"],
        "peak_rot_deg": a["peak_rot_rad"]["max"],
        "rms_null_rad": a["rms_null_rad"]["mean"],
        "settle_time_s": a["settle_time_s"]["mean"],
        "settled_fraction": agg["settled_fraction"],
        "saturated_pct": a["saturated_fraction"]["mean"],
        "diverged": agg["diverged"],
        "episodes": agg["episodes"],
    }


def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}"


def table(before: Mapping[str, Any], after: Mapping[str, Any]) -> str:
    """Aligned before/after table with the relative change."""
    lines = [f"{'held-out (same episodes)':<34}{'unit':<6}{'before':>11}{'after':>11}{'change':>9}"]
    lines.append("-" * len(lines[0]))
    for key, label, unit in SUMMARY_ROWS:
        b, a = before.get(key), after.get(key)
        change = ""
        if isinstance(b, (int, float)) and isinstance(a, (int, float)) and b and np.isfinite(b):
            change = f"{100.0 * (a - b) / abs(b):+.0f} %"
        lines.append(f"{label:<34}{unit:<6}{_fmt(b):>11}{_fmt(a):>11}{change:>9}")
    return "\n".join(lines)


def loss_figure(history: Sequence[Mapping[str, Any]]):
    """Minibatch and held-out loss against step and against wall time."""
    fig = blank_figure(3.6)
    ax_step, ax_wall = fig.subplots(1, 2, sharey=True)
    mb = [h for h in history if h.get("loss") is not None]
    ho = [h for h in history if h.get("heldout_loss") is not None]
    for ax, key, label in ((ax_step, "step", "Adam step"), (ax_wall, "wall_s", "wall time [s]")):
        if mb:
            ax.plot([h[key] for h in mb], [h["loss"] for h in mb], lw=1, label="minibatch")
        if ho:
            ax.plot(
                [h[key] for h in ho],
                [h["heldout_loss"] for h in ho],
                "o-",
                lw=1.5,
                label="held-out",
            )
        ax.set_xlabel(label)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    ax_step.set_ylabel("loss")
    ax_step.legend(fontsize=8)
    fig.suptitle("tuning loss (wall time includes compiling and evaluations)", fontsize=10)
    return fig


def before_after_figure(before, after, labels: tuple[str, str] = ("before", "after")):
    """Position and rotation error envelopes (median and max over episodes) of two
    :class:`nsi_jax.simulation.engine.SimResult` on the same held-out episodes."""
    fig = blank_figure(5.5)
    axes = fig.subplots(2, 1, sharex=True)
    for res, label, color in ((before, labels[0], "tab:gray"), (after, labels[1], "tab:blue")):
        env = np.asarray(res.envelope, np.float64)
        ok = ~np.asarray(res.metrics.diverged, bool)
        used = env[ok] if ok.any() else env
        t = (np.arange(env.shape[1]) + 0.5) * res.envelope_dt_s
        for ax, col, scale in ((axes[0], 0, 1e3), (axes[1], 1, 180.0 / np.pi)):
            x = used[:, :, col] * scale
            ax.fill_between(t, np.percentile(x, 50, 0), np.max(x, 0), color=color, alpha=0.2, lw=0)
            ax.plot(t, np.percentile(x, 50, 0), color=color, lw=1.5, label=f"{label}: median")
            ax.plot(t, np.max(x, 0), color=color, lw=0.8, ls="--", label=f"{label}: max")
    axes[0].set_ylabel("position error [mm]")
    axes[1].set_ylabel("rotation error [deg]")
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle(f"held-out episodes ({env.shape[0]}): error envelopes, same pushes", fontsize=10)
    return fig
