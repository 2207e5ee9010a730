"""``nsi-jax import``: a robot-side controller's YAML -> canonical gains YAML whose
``meta.robot_side`` keeps the family, controller name, options and the parameters as read, so a
later ``export`` to the same format writes the same numbers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import options
from .export import ROBOT_FORMATS, destination


def add(sub) -> None:
    s = sub.add_parser(
        "import",
        help="read a robot-side controller's YAML back into canonical gains",
        description="Read the gains of a robot-side controller's ros__parameters YAML into a "
        "canonical gains file (the family, options and parameters are kept in meta.robot_side).",
    )
    s.add_argument("file", help="robot-side ROS 2 parameter YAML")
    s.add_argument("--format", required=True, choices=ROBOT_FORMATS, help="its controller")
    s.add_argument("-o", "--output", required=True, help="canonical gains YAML to write")
    s.add_argument("--robot", default="panda", help="robot the gains are for (panda)")
    s.add_argument("--controller-name", default=None, help="which <name> entry to read")
    s.add_argument("--force", action="store_true", help="replace an existing output file")
    options.add_ros_name_args(s)
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``nsi-jax import FILE --format F -o gains.yaml``."""
    import nsi_jax
    from nsi_jax.files.gains_io import save_gains
    from nsi_jax.robot_formats import format_module, read

    src = Path(args.file).expanduser()
    out = destination(args.output, args.force)
    format_module(args.format)
    robot = options.with_ros_names(options.load_robot(args.robot), args)
    rsg = read(src, args.format, robot, controller_name=args.controller_name)
    meta = {
        "nsi_jax": nsi_jax.__version__,
        "tool": "nsi-jax import",
        "imported_from": str(src.resolve()),
        "robot_side": {
            "family": rsg.family,
            "controller_name": rsg.controller_name,
            "options": dict(rsg.options),
            "params": dict(rsg.extra.get("params") or {}),
        },
    }
    save_gains(out, rsg.gains, robot, overwrite=args.force, meta=meta)
    print(
        f"wrote {out} (canonical gains for {robot.name}, in {rsg.family}'s convention; "
        f"meta.robot_side keeps the file's parameters)"
    )
    return 0
