"""What ``identify`` writes: identified.yaml, identify.json, fit.png, and its printed table.

identified.yaml is an episode spec (``simulate --spec``, ``tune --spec``): the base spec with
its ``randomization`` ranges centred on the estimates ± one std and the identified delay (the
range of the plausible delays where the log cannot single one out). The
spec has one friction range and one damping-scale range for all joints: they span every
identified joint's estimate ± std and, where some joint of the group is not identifiable, the
base spec's range too (that joint keeps the scenario's guess: a held pose that excites one
joint's damping says nothing about the others'). Its payload COM is a ball about the flange:
the radius reaches the estimate plus its std. A group none of whose parameters is
identifiable keeps the base spec's range. The torque offset has no spec field: it is in
identify.json only.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import yaml

from nsi_jax.files.report import blank_figure, jsonable, save_png
from nsi_jax.runtime.atomic import write_text
from nsi_jax.simulation.episodes import EpisodeSpec

from .fit import Identification
from .unknowns import split


def _span(x, std, ok, floor=0.0, base=None):
    """(low, high) over the ``ok`` entries' x ± std, and over ``base`` (a range) if given."""
    lo = float(np.min((x - std)[ok]))
    hi = float(np.max((x + std)[ok]))
    if base is not None:
        lo, hi = min(lo, base[0]), max(hi, base[1])
    return (max(floor, lo), max(floor, hi))


def identified_spec(result: Identification, base: EpisodeSpec, n: int) -> EpisodeSpec:
    """``base`` with the identified randomization ranges and delay (module docstring)."""
    ok = np.array([s == "identified" for s in result.status])
    m, c, f, s, _ = split(result.x, n)
    sm, sc, sf, ss, _ = split(result.std, n)
    om, oc, of, os_, _ = split(ok, n)
    r = base.randomization
    changes = {}
    if om:
        changes["payload_mass_kg"] = _span(np.array([m]), np.array([sm]), np.array([True]))
    if oc.all() and om:
        changes["payload_com_m"] = float(np.linalg.norm(c) + np.linalg.norm(sc))
    unexcited = np.array([st == "not identifiable" for st in result.status])
    _, _, uf, us, _ = split(unexcited, n)
    if of.any():
        guess = r.joint_friction_Nm if uf.any() else None
        changes["joint_friction_Nm"] = _span(f, sf, of, base=guess)
    if os_.any():
        guess = r.joint_damping_scale if us.any() else None
        changes["joint_damping_scale"] = _span(s, ss, os_, base=guess)
    # the delays the log cannot tell apart: a range the tuner's episodes draw from
    delays = (min(result.delay_plausible), max(result.delay_plausible))
    sensing = dataclasses.replace(base.sensing, delay_steps=delays)
    return base.replace(randomization=dataclasses.replace(r, **changes), sensing=sensing)


def spec_yaml(spec: EpisodeSpec, header: str) -> str:
    body = yaml.safe_dump(spec.to_dict(), sort_keys=False, default_flow_style=None)
    return "".join(f"# {line}\n" for line in header.splitlines()) + body


def summary(result: Identification, log_info: dict, wall_s: float) -> dict:
    """The identify.json content."""
    lay = result.layout
    params = {
        name: {
            "value": float(result.x[i]),
            "std": float(result.std[i]) if result.status[i] == "identified" else None,
            "status": result.status[i],
            "prior": [float(lay.mean[i]), float(lay.std[i])],
        }
        for i, name in enumerate(lay.names)
    }
    return jsonable(
        {
            "parameters": params,
            "delay_steps": result.delay_steps,
            "delay_status": result.delay_status,
            "delay_plausible": list(result.delay_plausible),
            "delay_cost": {str(k): v for k, v in result.delay_cost.items()},
            "windows": {
                "steps": result.window_steps,
                "count": len(result.starts),
                "used": int(result.kept.sum()),
                "rejected_start_samples": result.starts[~result.kept].tolist(),
            },
            "residuals": {
                "rms_qdot_rad_s": result.rms_qdot_rad_s,
                "rms_q_rad": result.rms_q_rad,
                "rms_qdot_at_prior_rad_s": result.rms_qdot_prior_rad_s,
                "noise_ratio": result.noise_ratio,
            },
            "iterations": result.iterations,
            "log": log_info,
            "wall_s": wall_s,
        }
    )


def table(result: Identification) -> str:
    """The printed table: one parameter a line (frozen ones left out) and the delay."""
    lines = [f"{'parameter':<22}{'estimate':>11}{'± std':>10}  status"]
    for i, name in enumerate(result.layout.names):
        st = result.status[i]
        if st == "frozen":
            continue
        if st == "identified":
            lines.append(f"{name:<22}{result.x[i]:>11.4g}{result.std[i]:>10.2g}  identified")
        else:
            lines.append(f"{name:<22}{'—':>11}{'':>10}  not identifiable")
    best = result.delay_cost[result.delay_steps]
    s2 = result.noise_ratio**2
    gaps = ", ".join(f"{d}: +{(c - best) / s2:.3g}" for d, c in result.delay_cost.items())
    status = result.delay_status
    if status != "identified":
        status += f" (plausible {list(result.delay_plausible)})"
    lines.append(f"{'delay_steps':<22}{result.delay_steps:>11d}{'':>10}  {status}")
    lines.append(f"{'':<22}cost over the best delay [s²]: {gaps}")
    lines.append(
        f"windows used {int(result.kept.sum())}/{len(result.starts)}; residual RMS q̇ "
        f"{result.rms_qdot_rad_s:.3g} rad/s (at the prior {result.rms_qdot_prior_rad_s:.3g}), "
        f"q {result.rms_q_rad:.3g} rad"
    )
    return "\n".join(lines)


def fit_figure(t, measured, predicted, n: int):
    """Measured (grey) vs predicted (colour) joint velocities of consecutive windows."""
    fig = blank_figure(1.3 * n)
    axes = fig.subplots(n, 1, sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        for k in range(t.shape[0]):
            ax.plot(t[k], measured[k, :, j], color="0.6", lw=0.8)
            ax.plot(t[k], predicted[k, :, j], color=f"C{j % 10}", lw=1.2)
        ax.set_ylabel(f"q̇{j + 1} [rad/s]", fontsize=7)
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("t [s] (grey: measured, colour: predicted per window)")
    return fig


def busiest_windows(result: Identification, log_qdot: np.ndarray, count: int = 10) -> np.ndarray:
    """Indices of ``count`` consecutive windows (among the kept ones) with the most motion."""
    kept = np.flatnonzero(result.kept)
    W = result.window_steps
    motion = np.array([np.abs(log_qdot[s : s + W]).mean() for s in result.starts[kept]])
    k = min(count, len(kept))
    sums = np.convolve(motion, np.ones(k), mode="valid")
    first = int(np.argmax(sums))
    return kept[first : first + k]


def write_all(out: Path, spec: EpisodeSpec, header: str, info: dict, fig) -> list[Path]:
    """identified.yaml, identify.json and fit.png in ``out`` (atomic writes)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        write_text(out / "identified.yaml", spec_yaml(spec, header)),
        write_text(out / "identify.json", json.dumps(info, indent=2) + "\n"),
        save_png(fig, out / "fit.png"),
    ]
    return paths
