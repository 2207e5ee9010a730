"""``nsi-jax bench sweep``: the held-out loss along a stiffness scale (is the optimum interior?).

All task and null-space stiffnesses of the default gains are multiplied by s (damping ratio 1,
inertia-aware), each gain set is simulated on the same held-out episodes of the tuning scenario,
and the loss and its parts are printed and plotted (``sweep.png``): stiffer gains shrink the
tracking error, but the effort term (velocity noise through the damping, delay, the torque-rate
limit) grows with s, so the loss has a minimum inside the range.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_SCALES = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 15.0)


def sweep(robot, scales, episodes: int, seed: int):
    """[(s, aggregated loss, mean LossTerms dict, mean position RMS [mm])] for each scale."""
    import jax
    import numpy as np

    import nsi_jax
    from nsi_jax.simulation import engine

    from .. import objective as ob
    from ..params import Parameterization

    problem = ob.make_problem(robot, Parameterization.for_robot(robot), ob.DEFAULT_SPEC)
    rows = []
    for s in scales:
        g = nsi_jax.Gains.diagonal(
            robot.n, translational=200.0 * s, rotational=10.0 * s, nullspace=10.0 * s
        )
        res = engine.simulate(
            robot, g, ob.DEFAULT_SPEC, jax.random.key(seed), episodes, chunk_size=episodes
        )
        loss, terms = ob.heldout_loss(problem, res.metrics)
        parts = {k: float(np.mean(getattr(terms, k))) for k in terms._fields}
        rows.append((s, loss, parts, float(np.mean(res.metrics.rms_pos_m)) * 1e3))
    return rows


def figure(rows):
    from nsi_jax.files.report import blank_figure

    fig = blank_figure(3.8)
    ax = fig.subplots(1, 1)
    s = [r[0] for r in rows]
    ax.plot(s, [r[1] for r in rows], "o-", lw=2, color="black", label="loss")
    for key, color in (("position", "tab:blue"), ("effort", "tab:red"), ("rotation", "tab:green")):
        ax.plot(s, [r[2][key] for r in rows], ".--", color=color, label=key)
    best = min(rows, key=lambda r: r[1])
    ax.axvline(best[0], color="gray", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("stiffness scale s (task and null space, × default gains)")
    ax.set_ylabel("held-out loss")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.suptitle("default tuning scenario: the loss has an interior optimum", fontsize=10)
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="nsi-jax bench sweep", description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=None, help="folder for sweep.png")
    a = ap.parse_args(argv)
    import nsi_jax

    rows = sweep(nsi_jax.load_robot(a.robot), DEFAULT_SCALES, a.episodes, a.seed)
    print(f"{'scale':>6} {'loss':>10} {'position':>10} {'effort':>8} {'rotation':>9} {'RMS mm':>8}")
    for s, loss, parts, mm in rows:
        print(
            f"{s:6.2f} {loss:10.2f} {parts['position']:10.2f} {parts['effort']:8.2f} "
            f"{parts['rotation']:9.3f} {mm:8.2f}"
        )
    best = min(rows, key=lambda r: r[1])
    inside = best[0] not in (DEFAULT_SCALES[0], DEFAULT_SCALES[-1])
    print(f"minimum at s = {best[0]:g} ({'interior' if inside else 'AT THE EDGE'})")
    if a.out:
        from nsi_jax.files.report import save_png

        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        save_png(figure(rows), out / "sweep.png")
        print(f"wrote {out / 'sweep.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
