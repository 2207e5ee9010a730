"""Options shared by several commands, and the checks and loads behind them.

The robot options of every command (``--robot PATH --ee SITE_OR_BODY [--joints ...]``), the
several-processes options, the ROS names of ``export`` / ``import``; ``--spec``, ``--gains``
and ``--out`` as the commands read them (errors name the option).

Importing this module imports no jax, mujoco or numpy: the parser is built before jax starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from nsi_jax.errors import ConfigError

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


def load_robot(name: str, **options):
    """load_robot, cached per (name, options) in this process (compiled functions are cached
    per Robot). Without ``options``, the robot options (``--ee``, ``--joints``, ...) of the
    command line being run."""
    return load_robot_cached(name, **(options or CLI_OPTIONS))


def robot_from_args(args: argparse.Namespace):
    """The robot of ``--robot`` and the robot options."""
    return load_robot_cached(args.robot, **robot_options(args))


def add_distributed_args(parser: argparse.ArgumentParser) -> None:
    """``--coordinator``, ``--num-processes``, ``--process-id``, ``--distributed-timeout``
    (:func:`nsi_jax.runtime.distributed.spec_from_args` reads them; imports no jax)."""
    from nsi_jax.runtime.distributed import DEFAULT_TIMEOUT_S

    g = parser.add_argument_group(
        "several processes (jax.distributed; run the same command on every process)"
    )
    g.add_argument(
        "--coordinator",
        default=None,
        help="HOST:PORT of process 0 (it listens there), or 'auto' to let JAX detect the "
        "cluster (Slurm, Open MPI, ...); default: $JAX_COORDINATOR_ADDRESS with the two "
        "options below, else one process",
    )
    g.add_argument("--num-processes", type=int, default=None, help="number of processes N")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0 .. N-1")
    g.add_argument(
        "--distributed-timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds to wait for every process to join ({DEFAULT_TIMEOUT_S:g})",
    )


def add_ros_name_args(s) -> None:
    """--joint-names / --joint-prefix / --ee-frame: the robot's names on the ROS side."""
    g = s.add_mutually_exclusive_group()
    g.add_argument(
        "--joint-names",
        nargs="+",
        default=None,
        metavar="NAME",
        help="the arm joints' ROS names, in the robot's joint order (default: robot.yaml "
        "ros_joint_names, else the MJCF's)",
    )
    g.add_argument(
        "--joint-prefix",
        default=None,
        metavar="PREFIX",
        help="ROS joint names <PREFIX>joint1..n (e.g. fr3_)",
    )
    s.add_argument(
        "--ee-frame",
        default=None,
        metavar="FRAME",
        help="the end-effector frame's ROS name (default: robot.yaml ros_ee_frame)",
    )


def with_ros_names(robot, args: argparse.Namespace):
    """``robot`` with the ROS names of ``--joint-names`` / ``--joint-prefix`` / ``--ee-frame``."""
    from nsi_jax.errors import RobotModelError

    names = getattr(args, "joint_names", None)
    prefix = getattr(args, "joint_prefix", None)
    frame = getattr(args, "ee_frame", None)
    if prefix is not None:
        names = [f"{prefix}joint{i}" for i in range(1, robot.n + 1)]
    if names is None and frame is None:
        return robot
    try:
        return robot.with_ros_names(tuple(names) if names else None, frame)
    except RobotModelError as e:
        flag = "--ee-frame" if names is None else "--joint-names"
        raise ConfigError(f"{flag}: {e}") from None


def load_spec_arg(args: argparse.Namespace, robot, default):
    """The episode spec of ``--spec`` (or ``default``) with ``--duration`` applied, its push
    bodies checked on ``robot``; errors name the option."""
    from nsi_jax.simulation.episodes import EpisodeSpec, push_body_ids

    spec = default
    if args.spec is not None:
        try:
            spec = EpisodeSpec.from_yaml(args.spec)
        except ConfigError as e:
            raise ConfigError(f"--spec: {e}") from e
    if args.duration is not None:
        spec = spec.replace(timing=dataclasses.replace(spec.timing, duration_s=args.duration))
    try:
        push_body_ids(robot, spec)
    except ConfigError as e:
        where = f"{args.spec}: " if args.spec else ""
        raise ConfigError(f"--spec: {where}{e}") from e
    return spec


def load_gains_arg(args: argparse.Namespace, robot):
    """The canonical gains file of ``--gains``, or the default gains."""
    import nsi_jax
    from nsi_jax.files.gains_io import load_gains

    if args.gains is None:
        return nsi_jax.Gains.default(robot)
    try:
        return load_gains(args.gains, robot)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e


def check_out_dir(out: Path, overwrite: bool, create: bool = True) -> None:
    """Refuse a file or a non-empty folder (unless ``overwrite``); then create ``out``."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: '{out}' exists and is not a folder; choose a folder path")
    if out.is_dir() and not overwrite:
        entries = sorted(p.name for p in out.iterdir())
        if entries:
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            raise ConfigError(
                f"--out: folder '{out}' is not empty ({shown}); choose a new folder, or pass "
                "--overwrite to replace nsi-jax's output files in it"
            )
    if not create:
        return
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out: cannot create folder '{out}': {e.strerror or e}") from e
    if not os.access(out, os.W_OK):
        raise ConfigError(f"--out: folder '{out}' is not writable")
