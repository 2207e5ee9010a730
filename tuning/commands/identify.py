"""``nsi-jax identify LOG --robot R --out DIR``: fit the plant's unknowns to a robot log.

Writes identified.yaml (an episode spec for ``simulate --spec`` / ``tune --spec``),
identify.json and fit.png to ``--out`` and prints the table; nothing is written when the log
or an option is refused. Importing this module imports no jax.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from nsi_jax.cli import options
from nsi_jax.errors import ConfigError
from nsi_jax.identify.names import DEFAULT_FREE, GRAVITY_MODES, GROUPS


def add_identify(sub) -> None:
    """Add ``identify``; without ``--spec`` the base spec of identified.yaml is the tuning
    scenario (:data:`tuning.objective.DEFAULT_SPEC`)."""
    s = sub.add_parser(
        "identify",
        help="fit payload, friction, damping, torque offset and delay to a robot log",
        description="Replay a robot log's commanded torques in MJX on short windows restarted "
        "from the log and fit the plant's unknowns; writes identified.yaml (an episode spec "
        "for simulate/tune --spec), identify.json and fit.png to --out.",
    )
    s.add_argument("log", help="CSV log (t, q_i, dq_i, tau_i) or a ROS 2 bag folder")
    options.add_robot_args(s)
    s.add_argument("--out", required=True, help="output folder (new or empty)")
    s.add_argument(
        "--gravity",
        default="added-by-robot",
        choices=GRAVITY_MODES,
        help="added-by-robot (a Franka adds the nominal gravity itself; default) | in-command",
    )
    s.add_argument(
        "--free",
        default=",".join(DEFAULT_FREE),
        help=f"comma-separated groups to fit, of {', '.join(GROUPS)} (default: all but offset)",
    )
    s.add_argument("--delay", default="0,2", help="delay range searched, LOW,HIGH steps (0,2)")
    s.add_argument("--window-steps", type=int, default=50, help="steps per window (50)")
    s.add_argument("--max-windows", type=int, default=400, help="windows at most (400)")
    s.add_argument("--chunk", type=int, default=64, help="windows per compiled call (64)")
    s.add_argument("--max-iterations", type=int, default=12, help="LM iterations a fit (12)")
    s.add_argument("--spec", default=None, help="base EpisodeSpec YAML of identified.yaml")
    s.add_argument("--joint-topic", default="/joint_states", help="bag: JointState topic")
    s.add_argument(
        "--torque-topic",
        default="/effort_controller/commands",
        help="bag: commanded torque topic (Float64MultiArray, or JointState effort)",
    )
    s.add_argument(
        "--joint-names",
        default=None,
        help="bag: comma-separated joint names in the robot's order (robot.yaml's ROS names)",
    )
    s.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    s.add_argument("--no-cache", action="store_true", help="no caches (compile anew)")
    s.set_defaults(func=run)


def _delay_range(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--delay: expected LOW,HIGH steps, e.g. 0,2; got {text!r}") from None
    return lo, hi


def run(args: argparse.Namespace) -> int:
    from nsi_jax.identify.unknowns import Unknowns

    for name in ("window_steps", "max_windows", "chunk", "max_iterations"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')}: must be >= 1")
    unknowns = Unknowns(
        free=tuple(g.strip() for g in args.free.split(",") if g.strip()),
        delay_steps=_delay_range(args.delay),
    )
    log_path = Path(args.log).expanduser()
    if not log_path.exists():
        raise ConfigError(f"LOG: '{log_path}' not found")
    if args.spec is not None and not Path(args.spec).is_file():
        raise ConfigError(f"--spec: file '{args.spec}' not found")
    out = Path(args.out).expanduser()
    options.check_out_dir(out, args.overwrite, create=False)  # created once the fit is done
    return _identify(args, unknowns, log_path, out)


def _base_spec(args, robot):
    from ..objective import DEFAULT_SPEC

    args.duration = None
    return options.load_spec_arg(args, robot, DEFAULT_SPEC)


def _identify(args, unknowns, log_path: Path, out: Path) -> int:
    from nsi_jax.cli import caches
    from nsi_jax.identify import fit, outputs
    from nsi_jax.identify.log import read_csv

    t0 = time.perf_counter()
    caches.setup_compilation_cache(not args.no_cache)  # a short log is mostly compile
    robot = options.robot_from_args(args)
    base = _base_spec(args, robot)
    if log_path.is_dir():
        from nsi_jax.identify.bag import read_bag

        names = args.joint_names.split(",") if args.joint_names else None
        log = read_bag(log_path, robot, args.joint_topic, args.torque_topic, names, args.gravity)
    else:
        log = read_csv(log_path, robot.n, args.gravity)
    result = fit.identify(
        robot,
        log,
        unknowns,
        fit.FitOptions(
            window_steps=args.window_steps,
            max_windows=args.max_windows,
            chunk=args.chunk,
            max_iterations=args.max_iterations,
        ),
    )
    spec = outputs.identified_spec(result, base, robot.n)
    t, measured, predicted = fit.predict(
        robot, log, result, outputs.busiest_windows(result, log.qdot_rad_s), chunk=args.chunk
    )
    wall = time.perf_counter() - t0
    info = {
        "path": str(log_path),
        "samples": len(log),
        "duration_s": len(log) * log.dt_s,
        "dt_s": log.dt_s,
        "gravity": log.gravity,
        "robot": robot.name,
    }
    header = (
        f"nsi-jax identify {log_path.name} --robot {args.robot}: randomization ranges are the\n"
        f"estimates ± one std (identify.json); delay {result.delay_steps} steps"
    )
    outputs.write_all(
        out,
        spec,
        header,
        outputs.summary(result, info, wall),
        outputs.fit_figure(t, measured, predicted, robot.n),
    )
    print(outputs.table(result))
    print(f"wrote {out}/identified.yaml, identify.json, fit.png ({wall:.1f} s)")
    return 0
