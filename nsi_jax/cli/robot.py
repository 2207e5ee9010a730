"""``nsi-jax robot inspect`` (what :func:`nsi_jax.load_robot` understood of a model, its
:class:`~nsi_jax.plant.robot_plant.LoadReport`, as text) and ``nsi-jax robot init`` (the
``robot.yaml`` that makes the same load repeatable: ``load_robot("path/to/robot.yaml")``).
"""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

from nsi_jax.errors import ConfigError

from . import options

if TYPE_CHECKING:
    from nsi_jax.plant.robot import Robot


def _inspect(args: argparse.Namespace) -> int:
    print(format_report(options.robot_from_args(args)))
    return 0


def _init(args: argparse.Namespace) -> int:
    out = Path(args.output).expanduser()
    if out.exists() and not args.force:  # before loading anything
        raise ConfigError(
            f"-o: '{out}' exists; choose another path or pass --force to overwrite it"
        )
    robot = options.robot_from_args(args)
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


def add(sub) -> None:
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
    options.add_robot_args(i, default=None)
    i.set_defaults(func=_inspect)
    n = rs.add_parser(
        "init",
        help="write the robot.yaml of an MJCF arm",
        description="Load an MJCF arm as `robot inspect` does and write its robot.yaml "
        "(atomic write; an existing file is kept unless --force).",
    )
    n.add_argument("robot", help="MJCF .xml (or robot.yaml, folder, built-in name)")
    options.add_robot_args(n, default=None)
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


def _num(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:g}"


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it is below it."""
    try:
        return str(Path(path).relative_to(Path.cwd()))
    except ValueError:
        return path


def format_report(robot: Robot) -> str:
    """Multi-line, human-readable report of how ``robot``'s plant was built."""
    rep = robot.report
    if rep is None:
        return f"{robot!r} (no load report)"
    kind, name = rep.ee
    off = ", ".join(f"{x:g}" for x in rep.ee_offset_m)
    on = f" on body {rep.ee_body!r}" if kind == "site" else ""
    lines = [
        f"robot      {robot.name}  ({_shown(rep.source)})",
        f"arm        n = {robot.n} joints (r = {robot.r}), chain to {kind} {name!r}{on}",
        f"ee frame   site {rep.ee_site!r} (offset [{off}] m in the {kind} frame)",
        f"q0         [{', '.join(f'{x:.4g}' for x in robot.q0)}]  from {rep.q0_source}",
        "joints     name             type    range               torque  from"
        "                              velocity  from",
    ]
    for i, jn in enumerate(rep.arm_joints):
        lo, hi = robot.q_limits[i]
        rng = "continuous" if math.isinf(lo) and math.isinf(hi) else f"[{lo:.4g}, {hi:.4g}]"
        lines.append(
            f"           {jn:<16} {rep.joint_types[i]:<7} {rng:<19} "
            f"{_num(rep.torque_limits_Nm[i]):>6}  {rep.torque_limit_sources[i]:<33} "
            f"{_num(rep.velocity_limits_rad_s[i]):>8}  {rep.velocity_limit_sources[i]}"
        )
    lines.append("           (torque in Nm, or N for slide joints; velocity in rad/s or m/s)")
    if "none" in rep.velocity_limit_sources:
        lines.append(
            "           no velocity limits in the MJCF: add velocity_limits_rad_s to robot.yaml "
            "(nsi-jax robot init --velocity-limits ...)"
        )
    held = ", ".join(f"{n}={'/'.join(f'{v:.4g}' for v in vals)}" for n, vals in rep.held_joints)
    lines.append(f"held       {held or 'none'}" + (f"  (from {rep.held_from})" if held else ""))
    if rep.actuators:
        lines.append(f"actuators  {len(rep.actuators)} neutralized (deleted from the plant):")
        for a in rep.actuators:
            fr = f"forcerange [{a.forcerange[0]:g}, {a.forcerange[1]:g}]" if a.forcerange else ""
            cr = f"ctrlrange [{a.ctrlrange[0]:g}, {a.ctrlrange[1]:g}]" if a.ctrlrange else ""
            extra = ", ".join(x for x in (f"gear {a.gear:g}", fr, cr) if x)
            lines.append(f"           {a.name:<16} {a.kind:<8} on {a.target}  ({extra})")
    else:
        lines.append("actuators  none in the model")
    if rep.contacts_kept:
        lines.append("contacts   kept (contacts=True)")
    else:
        pairs = f", {rep.contact_pairs_removed} contact pair(s) deleted" * bool(
            rep.contact_pairs_removed
        )
        lines.append(
            f"contacts   disabled on {rep.contact_geoms_disabled} collidable geom(s){pairs} "
            "(keep them with contacts=True / --contacts)"
        )
    if rep.mesh_geoms_dropped:
        lines.append(f"meshes     {rep.mesh_geoms_dropped} mesh geom(s) dropped")
    for r in rep.removed:
        lines.append(f"removed    {r}")
    lines.append(
        f"mass       {rep.total_mass_kg:.4g} kg in all, {rep.moving_mass_kg:.4g} kg moving "
        "with the arm"
    )
    lines.append(f"manip.     sqrt(det(J J^T)) at q0 = {rep.manipulability_q0:.4g}")
    for w in rep.warnings:
        lines.append(f"warning    {w}")
    if not rep.warnings:
        lines.append("warnings   none")
    return "\n".join(lines)


def robot_metadata(robot: Robot, yaml_path: Path, name: str | None = None) -> dict:
    """The ``robot.yaml`` mapping that reloads ``robot`` as it was loaded, with the model path
    relative to ``yaml_path``'s folder."""
    rep = robot.report
    model = os.path.relpath(Path(robot.path).resolve(), Path(yaml_path).resolve().parent)
    ee = rep.ee[1]
    meta: dict = {
        "name": name or robot.name,
        "description": f"{robot.n}-joint arm from {Path(robot.path).name} (nsi-jax robot init)",
        "model": model,
        "ee": ee,
    }
    if any(rep.ee_offset_m):
        meta["ee_offset_m"] = [float(x) for x in rep.ee_offset_m]
    if rep.joints_given:
        meta["joints"] = list(rep.arm_joints)
    if rep.contacts_kept:
        meta["contacts"] = True
    meta["q0_rad"] = [round(float(x), 9) for x in robot.q0]
    meta["torque_limits_Nm"] = [float(x) for x in robot.torque_limits]
    if all(math.isfinite(v) for v in robot.velocity_limits):
        meta["velocity_limits_rad_s"] = [float(x) for x in robot.velocity_limits]
    if robot.gain_bounds:
        meta["gain_bounds"] = {k: list(v) for k, v in robot.gain_bounds.items()}
    sources = sorted({re.sub(r"'[^']*' ", "", src) for src in rep.torque_limit_sources})
    meta["sources"] = [
        f"written by nsi-jax robot init from {Path(robot.path).name}",
        f"q0_rad from {rep.q0_source}; torque limits from {', '.join(sources)}",
    ]
    return meta


def write_robot_yaml(robot: Robot, path: str | Path, force: bool = False, name: str | None = None):
    """Write :func:`robot_metadata` to ``path`` atomically; refuse an existing file unless
    ``force``."""
    import yaml

    from nsi_jax.files.report import atomic_write

    p = Path(path).expanduser()
    if p.exists() and not force:
        raise ConfigError(f"-o: '{p}' exists; choose another path or pass --force to overwrite it")
    if not p.parent.is_dir():
        raise ConfigError(f"-o: folder '{p.parent}' does not exist; create it first")
    text = "# nsi_jax robot metadata (nsi-jax robot init); edit limits and gain bounds freely\n"
    text += yaml.safe_dump(robot_metadata(robot, p, name), sort_keys=False, width=100)
    return atomic_write(p, lambda f: f.write(text.encode()))
