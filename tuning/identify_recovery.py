"""Recovery of hidden plant parameters by ``nsi-jax identify`` on synthetic 20 s logs, and
tuning on the identified spec vs the default one.

``python -m tuning.identify_recovery --robot panda --out runs/id_panda [--tune]``:

1. draws hidden parameters (:meth:`nsi_jax.identify.synthetic.Truth.draw`, torque offset 0:
   on a held pose it is a constant torque like the payload's weight, so the fit keeps it
   frozen), records a log with :func:`~nsi_jax.identify.synthetic.make_log` (the default
   tuning scenario: its gains, a push a second, its sensor noise) and writes it as CSV and as a
   ROS 2 bag;
2. runs ``nsi-jax identify`` on the CSV (cold), then on the bag in the same process (warm: its
   programs compiled), and prints each estimate next to the truth with the issue's tolerance;
3. with ``--tune``: tunes on the identified spec and on the default spec
   (``nsi-jax tune``) and evaluates both tuned gains on held-out episodes drawn with the true
   parameters (:func:`true_spec`), printing each held-out loss.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def true_spec(base, truth):
    """``base`` with the randomization pinned to the truth: payload mass, a COM ball of the
    true COM's radius, friction and damping-scale ranges over the joints' true values (the
    spec has one range for all joints), the true delay."""
    from nsi_jax.simulation.episodes import RandomizationSpec

    r = RandomizationSpec(
        payload_mass_kg=(truth.payload_mass_kg,) * 2,
        payload_com_m=float(np.linalg.norm(truth.payload_com_m)),
        joint_damping_scale=(min(truth.damping_scale), max(truth.damping_scale)),
        joint_friction_Nm=(min(truth.friction_Nm), max(truth.friction_Nm)),
    )
    sensing = dataclasses.replace(base.sensing, delay_steps=(truth.delay_steps,) * 2)
    return base.replace(randomization=r, sensing=sensing)


def compare(result: dict, truth, moved: np.ndarray, nominal_damping: np.ndarray) -> list[str]:
    """Lines: estimate, truth, error and the issue's tolerance for each parameter."""
    p = result["parameters"]
    lines = []

    def row(name, true, tol, unit, scale=1.0):
        e = p[name]
        if e["status"] != "identified":
            lines.append(f"{name:<22} true {true * scale:9.4f}  {e['status']}")
            return
        err = abs(e["value"] - true) * scale
        ok = "ok" if err <= tol else "MISS"
        lines.append(
            f"{name:<22} true {true * scale:9.4f} est {e['value'] * scale:9.4f} ± "
            f"{(e['std'] or 0) * scale:7.4f}  |err| {err:.4f} {unit} (tol {tol:.4g}) {ok}"
        )

    m = truth.payload_mass_kg
    row("payload_mass_kg", m, max(0.05 * m, 0.05), "kg")
    for a, c in zip("xyz", truth.payload_com_m, strict=True):
        row(f"payload_com_{a}_m", c, 0.01, "m")
    for j, f in enumerate(truth.friction_Nm):
        row(f"friction_{j + 1}_Nm", f, 0.1 if moved[j] else np.inf, "Nm")
    for j, s in enumerate(truth.damping_scale):
        true_d = s * nominal_damping[j]  # Nm s/rad
        tol = max(0.25 * true_d, 0.05)
        row(f"damping_{j + 1}_scale", s, tol, "Nm s/rad", scale=nominal_damping[j])
    d = result["delay_steps"]
    ok = "ok" if d == truth.delay_steps else "MISS"
    lines.append(f"{'delay_steps':<22} true {truth.delay_steps} est {d}  {ok}")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=1, help="hidden parameters' seed (1)")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--max-windows", type=int, default=400)
    ap.add_argument("--tune", action="store_true", help="also tune and evaluate (slow)")
    ap.add_argument("--tune-steps", type=int, default=20)
    ap.add_argument("--tune-batch", type=int, default=16)
    ap.add_argument("--tune-heldout", type=int, default=64)
    ap.add_argument("--eval-episodes", type=int, default=64)
    args = ap.parse_args(argv)

    import nsi_jax
    from nsi_jax.identify.bag import write_bag
    from nsi_jax.identify.log import write_csv
    from nsi_jax.identify.synthetic import Truth, make_log

    from .cli import main as cli
    from .objective import DEFAULT_SPEC

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=False)
    robot = nsi_jax.load_robot(args.robot)
    truth = dataclasses.replace(Truth.draw(args.seed, robot.n), offset_Nm=(0.0,) * robot.n)
    print("truth:", json.dumps(dataclasses.asdict(truth)))
    t0 = time.perf_counter()
    log = make_log(robot, truth, DEFAULT_SPEC, duration_s=args.duration, seed=args.seed)
    print(f"make_log: {len(log)} samples in {time.perf_counter() - t0:.1f} s")
    csv = write_csv(log, out / "log.csv")
    names = list(robot.ros_joint_names or robot.joint_names)
    bag = write_bag(log, out / "log_bag", names)
    moved = np.max(np.abs(log.qdot_rad_s), axis=0) > 0.1  # 20 noise stds
    print("joints that moved (|q̇| > 0.1 rad/s):", np.flatnonzero(moved) + 1)
    common = ["--robot", args.robot, "--max-windows", str(args.max_windows)]
    damping = np.asarray(robot.mj_model.dof_damping, np.float64)
    for label, src in (("csv cold", csv), ("bag warm", bag)):
        dest = out / label.replace(" ", "_")
        t0 = time.perf_counter()
        assert cli(["identify", str(src), "--out", str(dest), *common]) == 0
        wall = time.perf_counter() - t0
        print(f"identify ({label}): {wall:.1f} s wall")
        result = json.loads((dest / "identify.json").read_text())
        print(f"--- recovery ({label}) ---")
        print("\n".join(compare(result, truth, moved, damping)), flush=True)
    if args.tune:
        _tune_and_evaluate(args, out, robot, truth, cli)
    return 0


def _tune_and_evaluate(args, out: Path, robot, truth, cli) -> None:
    import jax

    from nsi_jax.files.gains_io import load_gains
    from nsi_jax.simulation import engine

    from . import objective as obj
    from .params import Parameterization

    truth_spec = true_spec(obj.DEFAULT_SPEC, truth)
    problem = obj.make_problem(
        robot, Parameterization.for_robot(robot), truth_spec, obj.ObjectiveSpec(), None, "mean"
    )
    tune_args = ["--robot", args.robot, "--steps", str(args.tune_steps), "--no-progress"]
    tune_args += ["--batch", str(args.tune_batch), "--heldout", str(args.tune_heldout)]
    for label, spec in (("identified", out / "csv_cold" / "identified.yaml"), ("default", None)):
        dest = out / f"tune_{label}"
        extra = [] if spec is None else ["--spec", str(spec)]
        assert cli(["tune", "--out", str(dest), *tune_args, *extra]) == 0
        gains = load_gains(dest / "gains.yaml", robot)
        res = engine.simulate(robot, gains, truth_spec, jax.random.key(424242), args.eval_episodes)
        loss, _ = obj.heldout_loss(problem, res.metrics)
        print(f"tuned on the {label} spec: held-out loss on the true parameters {loss:.4g}")


if __name__ == "__main__":
    raise SystemExit(main())
