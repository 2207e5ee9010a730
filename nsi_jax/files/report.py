"""Reports of a batched simulation: a text summary table, ``metrics.json``, ``episodes.csv`` and
two plots (``envelope.png``, ``by_body.png``), from an :class:`nsi_jax.simulation.engine.SimResult`.

Every file is written atomically (a temporary file in the output folder, then ``os.replace``),
so an interrupted run never leaves a half-written file under a final name. Plots use
matplotlib's Agg canvas directly (no pyplot, no global backend switch).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from ..runtime.atomic import atomic_write as atomic_write
from ..runtime.atomic import write_text as write_text
from ..simulation.metrics import SUMMARY_ROWS, aggregate

if TYPE_CHECKING:
    from ..plant.robot import Robot
    from ..simulation.engine import SimResult

OUTPUT_FILES = ("metrics.json", "episodes.csv", "envelope.png", "by_body.png")

_LABELS = {
    "rms_pos_m": "position error, RMS",
    "peak_pos_m": "position error, peak",
    "rms_rot_rad": "rotation error, RMS",
    "peak_rot_rad": "rotation error, peak",
    "rms_null_rad": "null-space error, RMS",
    "peak_null_rad": "null-space error, peak",
    "settle_time_s": "settling time (settled pushes)",
    "peak_tau_Nm": "peak |torque|, worst joint",
    "peak_tau_rate_Nm_s": "peak |torque rate|, worst joint",
    "saturated_fraction": "steps at a torque limit",
}


# ---------------------------------------------------------------------------------------------
# text


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.4g}"


def summary_table(agg: Mapping[str, Any]) -> str:
    """Aligned text table (metric, unit, mean, p95, max) of
    :func:`nsi_jax.simulation.metrics.aggregate`,
    followed by the episode count, diverged count and settled fraction."""
    rows = [("metric", "unit", "mean", "p95", "max")]
    for key, st in agg["metrics"].items():
        rows.append(
            (
                _LABELS.get(key, key),
                st["unit"],
                _fmt(st["mean"]),
                _fmt(st["p95"]),
                _fmt(st["max"]),
            )
        )
    w = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = []
    for j, r in enumerate(rows):
        lines.append(
            f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:>{w[2]}}  {r[3]:>{w[3]}}  {r[4]:>{w[4]}}"
        )
        if j == 0:
            lines.append("-" * len(lines[0]))
    n, bad = agg["episodes"], agg["diverged"]
    settled = agg["settled_fraction"]
    lines.append("-" * len(lines[0]))
    lines.append(
        f"episodes {n}   diverged {bad} ({100.0 * bad / max(n, 1):.1f} %)   "
        f"settled pushes {_fmt(100.0 * settled)} %   (statistics over non-diverged episodes)"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# plain JSON data (files are written by nsi_jax.runtime.atomic)


def jsonable(x: Any) -> Any:
    """Plain JSON data: numpy scalars/arrays to Python, non-finite floats to null."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def versions() -> dict[str, str]:
    import jax
    import jaxlib

    from .. import __version__

    return {
        "nsi_jax": __version__,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }


# ---------------------------------------------------------------------------------------------
# per-episode table


def _body_names(robot: Robot, ids: np.ndarray) -> list[str]:
    m = robot.mj_model
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) or str(int(b)) for b in ids]


def _join(values) -> str:
    return ";".join(str(v) for v in values)


def _g(x: Any) -> str:
    return f"{float(x):.6g}"


def episodes_csv(result: SimResult, robot: Robot) -> str:
    """One row per episode: pushes (bodies, peak force [N], onset [s], duration [s]; ';'-joined
    per push), payload [kg], delay [steps], every scalar metric (SI units), per-push settling,
    worst-joint peak torque and torque rate, diverged."""
    m, ep = result.metrics, result.episodes
    dt = result.spec.timing.control_dt_s
    n_ep = int(np.asarray(m.diverged).shape[0])
    scalar = (
        "rms_pos_m",
        "peak_pos_m",
        "rms_rot_rad",
        "peak_rot_rad",
        "rms_null_rad",
        "peak_null_rad",
        "saturated_fraction",
    )
    header = [
        "episode",
        "push_bodies",
        "push_force_N",
        "push_onset_s",
        "push_duration_s",
        "payload_kg",
        "delay_steps",
        *scalar,
        "settle_time_s",
        "settled",
        "peak_tau_worst_Nm",
        "peak_tau_worst_joint",
        "peak_tau_rate_worst_Nm_s",
        "diverged",
        "diverged_step",
    ]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    push_body = np.asarray(ep.push_body)
    force = np.linalg.norm(np.asarray(ep.push_force_world), axis=-1)
    onset = np.asarray(ep.push_onset) * dt
    dur = np.asarray(ep.push_steps) * dt
    tau = np.asarray(m.peak_tau_Nm)
    rate = np.asarray(m.peak_tau_rate_Nm_s)
    for i in range(n_ep):
        w.writerow(
            [
                i,
                _join(_body_names(robot, push_body[i])),
                _join(_g(f) for f in force[i]),
                _join(_g(t) for t in onset[i]),
                _join(_g(t) for t in dur[i]),
                _g(np.asarray(ep.payload_mass)[i]),
                int(np.asarray(ep.delay)[i]),
                *(_g(np.asarray(getattr(m, k))[i]) for k in scalar),
                _join(_g(t) for t in np.asarray(m.settle_time_s)[i]),
                _join(int(s) for s in np.asarray(m.settled)[i]),
                _g(tau[i].max()),
                robot.joint_names[int(tau[i].argmax())],
                _g(rate[i].max()),
                int(np.asarray(m.diverged)[i]),
                int(np.asarray(m.diverged_step)[i]),
            ]
        )
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# plots


def preload_plotting() -> None:
    """Import matplotlib's figure and Agg canvas in a background thread (about 0.4 s), so a
    command that writes figures after a run pays it while the run computes, not after it.
    Safe to call more than once; a failed import surfaces later, where the figure is made."""
    import threading

    def load():
        try:
            import matplotlib.backends.backend_agg
            import matplotlib.figure  # noqa: F401
        except Exception:  # the real import, in blank_figure, reports it
            pass

    threading.Thread(target=load, name="nsi_jax-preload-matplotlib", daemon=True).start()


def blank_figure(height: float):
    """An empty matplotlib figure, 8 in wide and ``height`` in high, drawn without a GUI
    backend (what every figure of the reports starts from)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG file at ``path`` (atomically); returns ``path``."""
    return atomic_write(path, lambda f: fig.savefig(f, format="png"))


def envelope_figure(result: SimResult):
    """Position (mm) and rotation (deg) error envelopes over time: median, p95 and max across
    the non-diverged episodes (all episodes if every one diverged)."""
    env = np.asarray(result.envelope, np.float64)  # (E, T_dec, 2)
    ok = ~np.asarray(result.metrics.diverged, bool)
    used = env[ok] if ok.any() else env
    t = (np.arange(env.shape[1]) + 0.5) * result.envelope_dt_s
    t_end = result.spec.timing.steps * result.spec.timing.control_dt_s
    fig = blank_figure(6.0)
    axes = fig.subplots(2, 1, sharex=True)
    push = result.spec.pushes
    for ax, col, scale, unit, name in (
        (axes[0], 0, 1e3, "mm", "position error |p − p_d|"),
        (axes[1], 1, 180.0 / np.pi, "deg", "rotation error |e_R|"),
    ):
        x = used[:, :, col] * scale
        med, p95, mx = (np.percentile(x, 50, 0), np.percentile(x, 95, 0), np.max(x, 0))
        ax.fill_between(t, p95, mx, color="tab:blue", alpha=0.15, lw=0, label="p95 – max")
        ax.fill_between(t, med, p95, color="tab:blue", alpha=0.35, lw=0, label="median – p95")
        ax.plot(t, med, color="tab:blue", lw=1.5, label="median")
        ax.plot(t, mx, color="tab:blue", lw=0.8, ls="--", label="max")
        if push.count > 0 and push.onset_s[0] < t_end:
            lo, hi = push.onset_s[0], min(push.onset_s[1], t_end)
            ax.axvspan(lo, hi, color="tab:orange", alpha=0.08, label="push onset range")
        ax.set_xlim(0.0, t_end)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    n_bad = int((~ok).sum())
    fig.suptitle(
        f"error envelope over {int(ok.sum()) if ok.any() else env.shape[0]} episodes "
        f"(max per {result.envelope_dt_s * 1e3:.0f} ms window; {n_bad} diverged excluded)",
        fontsize=10,
    )
    return fig


def by_body_figure(result: SimResult, robot: Robot):
    """Box plot of the peak position error (mm) per first-pushed body (non-diverged episodes)."""
    peak = np.asarray(result.metrics.peak_pos_m, np.float64) * 1e3
    ok = ~np.asarray(result.metrics.diverged, bool)
    push_body = np.asarray(result.episodes.push_body)
    fig = blank_figure(4.5)
    ax = fig.subplots()
    if push_body.ndim == 2 and push_body.shape[1] > 0:
        names = list(result.push_body_names)
        first = np.asarray(_body_names(robot, push_body[:, 0]))
        for nm in sorted(set(first) - set(names)):
            names.append(nm)
        data = [peak[ok & (first == nm)] for nm in names]
        title = "peak position error by first-pushed body"
    else:
        names, data = ["no pushes"], [peak[ok]]
        title = "peak position error (no pushes in the spec)"
    labels = [f"{nm}\n(n={len(x)})" for nm, x in zip(names, data, strict=True)]
    kept = [(lb, x) for lb, x in zip(labels, data, strict=True) if len(x)]
    if kept:
        ax.boxplot([x for _, x in kept], whis=(5, 95))
        ax.set_xticks(range(1, len(kept) + 1), [lb for lb, _ in kept])
    else:
        ax.text(0.5, 0.5, "every episode diverged", ha="center", transform=ax.transAxes)
    ax.set_ylabel("peak position error [mm]")
    ax.set_title(f"{title} (whiskers p5–p95)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return fig


# ---------------------------------------------------------------------------------------------
# all outputs


def write_outputs(
    result: SimResult, out_dir: str | Path, robot: Robot, meta: Mapping[str, Any] | None = None
) -> dict[str, Path]:
    """Write ``metrics.json``, ``episodes.csv``, ``envelope.png`` and ``by_body.png`` into
    ``out_dir`` (created if missing; existing files of these names are replaced atomically).

    ``metrics.json`` holds ``{"aggregate": metrics.aggregate(...), "meta": {...}}``; ``meta`` is
    the caller's mapping (seed, gains, wall times, ...) completed with the robot, episode count,
    spec (as a dict) and library versions where the caller did not set them.

    Returns the paths by file name.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(result.metrics)
    full_meta = dict(meta or {})
    full_meta.setdefault("robot", robot.name)
    full_meta.setdefault("episodes", agg["episodes"])
    full_meta.setdefault("spec", result.spec.to_dict())
    full_meta.setdefault("versions", versions())
    full_meta.setdefault("units", {k: u for k, _, u in SUMMARY_ROWS})
    doc = {"aggregate": agg, "meta": full_meta}
    paths = {
        "metrics.json": write_text(
            out / "metrics.json", json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n"
        ),
        "episodes.csv": write_text(out / "episodes.csv", episodes_csv(result, robot)),
        "envelope.png": save_png(envelope_figure(result), out / "envelope.png"),
        "by_body.png": save_png(by_body_figure(result, robot), out / "by_body.png"),
    }
    return paths
