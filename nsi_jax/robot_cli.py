"""The robot options of every command (``--robot PATH --ee SITE_OR_BODY [--joints ...]``) and
the ``nsi-jax robot`` sub-command (``inspect``, ``init``).

Importing this module imports no jax, mujoco or numpy: the parser is built before jax starts.
"""

from __future__ import annotations

import argparse

_ROBOTS: dict[tuple, object] = {}
CLI_OPTIONS: dict = {}
"""load_robot options of the command line being run (set by :func:`nsi_jax.cli.main`)."""


def add_robot_args(parser: argparse.ArgumentParser, default: str | None = "panda") -> None:
    """Add ``--robot``, ``--ee``, ``--ee-offset``, ``--joints``, ``--contacts``,
    ``--drop-meshes`` and ``--torque-limits`` to ``parser``."""
    if default is not None:
        parser.add_argument(
            "--robot",
            default=default,
            help=f"built-in name, robot.yaml, folder or MJCF .xml ({default})",
        )
    parser.add_argument(
        "--ee", default=None, help="end-effector site or body of an MJCF (robot.yaml's if absent)"
    )
    parser.add_argument(
        "--ee-offset",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="end-effector offset [m] in the --ee site's or body's frame",
    )
    parser.add_argument(
        "--joints",
        nargs="+",
        default=None,
        metavar="JOINT",
        help="arm joints (default: the chain from the base to --ee; others are held)",
    )
    parser.add_argument(
        "--contacts", action="store_true", help="keep the model's contacts (off by default)"
    )
    parser.add_argument(
        "--drop-meshes", action="store_true", help="drop mesh geoms (for missing mesh files)"
    )
    parser.add_argument(
        "--torque-limits",
        type=float,
        nargs="+",
        default=None,
        metavar="NM",
        help="torque limits [Nm], one per arm joint (override the model's)",
    )


def robot_options(args: argparse.Namespace) -> dict:
    """``load_robot`` keyword arguments of the robot options in ``args``."""
    opts = {}
    if getattr(args, "ee", None) is not None:
        opts["ee"] = args.ee
    if getattr(args, "ee_offset", None) is not None:
        opts["ee_offset_m"] = tuple(args.ee_offset)
    if getattr(args, "joints", None) is not None:
        opts["joints"] = tuple(j for arg in args.joints for j in arg.split(",") if j)
    if getattr(args, "contacts", False):
        opts["contacts"] = True
    if getattr(args, "drop_meshes", False):
        opts["meshes"] = "drop"
    if getattr(args, "torque_limits", None) is not None:
        opts["torque_limits_Nm"] = tuple(args.torque_limits)
    return opts


def load_robot_cached(name: str, **options):
    """load_robot, cached per (name, options) in this process (compiled functions are cached
    per Robot); errors are prefixed with ``--robot:``."""
    import nsi_jax

    key = (str(name), tuple(sorted(options.items())))
    if key not in _ROBOTS:
        try:
            _ROBOTS[key] = nsi_jax.load_robot(name, **options)
        except nsi_jax.NsiJaxError as e:
            raise type(e)(f"--robot: {e}") from e
    return _ROBOTS[key]


def robot_from_args(args: argparse.Namespace):
    """The robot of ``--robot`` and the robot options."""
    return load_robot_cached(args.robot, **robot_options(args))


def _inspect(args: argparse.Namespace) -> int:
    from .robot_report import format_report

    print(format_report(robot_from_args(args)))
    return 0


def _init(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .errors import ConfigError
    from .robot_report import write_robot_yaml

    out = Path(args.output).expanduser()
    if out.exists() and not args.force:  # before loading anything
        raise ConfigError(
            f"-o: '{out}' exists; choose another path or pass --force to overwrite it"
        )
    robot = robot_from_args(args)
    if args.velocity_limits is not None:
        if len(args.velocity_limits) != robot.n:
            raise ConfigError(
                f"--velocity-limits: {robot.n} values (one per arm joint), got "
                f"{len(args.velocity_limits)}"
            )
        import dataclasses

        import numpy as np

        robot = dataclasses.replace(robot, velocity_limits=np.asarray(args.velocity_limits, float))
    path = write_robot_yaml(robot, out, force=args.force, name=args.name)
    print(f"wrote {path} (load it with --robot {path})")
    return 0


def add_robot_command(sub) -> None:
    """Add ``robot inspect`` and ``robot init`` to the sub-parsers ``sub``."""
    s = sub.add_parser(
        "robot",
        help="inspect an MJCF arm, or write its robot.yaml",
        description="Show how nsi_jax reads a robot model, or write the robot.yaml for it.",
    )
    rs = s.add_subparsers(dest="robot_command", required=True)
    i = rs.add_parser(
        "inspect",
        help="print arm joints, held joints, limits and their sources, neutralized actuators",
        description="Print what load_robot understood: arm joints, held joints, torque and "
        "velocity limits with where each came from, neutralized actuators, disabled contacts, "
        "end-effector frame, total mass, manipulability at q0, warnings.",
    )
    i.add_argument("robot", help="built-in name, robot.yaml, folder or MJCF .xml")
    add_robot_args(i, default=None)
    i.set_defaults(func=_inspect)
    n = rs.add_parser(
        "init",
        help="write the robot.yaml of an MJCF arm",
        description="Load an MJCF arm as `robot inspect` does and write its robot.yaml "
        "(atomic write; an existing file is kept unless --force).",
    )
    n.add_argument("robot", help="MJCF .xml (or robot.yaml, folder, built-in name)")
    add_robot_args(n, default=None)
    n.add_argument("-o", "--output", required=True, help="robot.yaml to write")
    n.add_argument("--force", action="store_true", help="overwrite an existing -o file")
    n.add_argument("--name", default=None, help="robot name (default: the model file's stem)")
    n.add_argument(
        "--velocity-limits",
        type=float,
        nargs="+",
        default=None,
        metavar="RAD_S",
        help="velocity limits [rad/s], one per arm joint",
    )
    n.set_defaults(func=_init)
