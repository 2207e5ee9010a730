"""``nsi-jax export``: canonical gains YAML -> a robot-side controller's YAML.

The gains go through :func:`nsi_jax.robot_formats.convert` unless the canonical file's
``meta.robot_side.family`` already is the target family (as after an ``import`` or a tune within
that family); the header holds the provenance and the list of changes, which also go to stderr.
What a lossy conversion costs is said by the assessors of an :class:`~nsi_jax.cli.Extension`
(the ``tuning`` package re-simulates; ``nsi_jax`` alone does not simulate on export).
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from nsi_jax.errors import ConfigError
from nsi_jax.files.family_names import FAMILIES

from . import options

ROBOT_FORMATS = FAMILIES


def add(sub, assessors: Sequence[str] = ()) -> None:
    """``export``; ``assessors``: ``"module:function"`` names of ``f(meta, rsg, robot) ->
    list[str]`` that say what a lossy conversion costs."""
    s = sub.add_parser(
        "export",
        help="write canonical gains as a robot-side controller's ROS 2 parameter YAML",
        description="Convert canonical gains to the ros__parameters YAML of a robot-side "
        "controller; what the target cannot hold exactly is listed in the header and on stderr.",
    )
    s.add_argument("gains", help="canonical gains YAML (nsi_jax_gains: 1)")
    s.add_argument("--format", required=True, choices=ROBOT_FORMATS, help="target controller")
    s.add_argument("-o", "--output", required=True, help="file to write (new, or --force)")
    s.add_argument("--robot", default=None, help="robot (default: the gains file's robot)")
    s.add_argument("--controller-name", default=None, help="the <name> of <name>: ros__parameters")
    s.add_argument("--strict", action="store_true", help="refuse if anything would change")
    s.add_argument("--clip", action="store_true", help="clamp out-of-range values (listed)")
    s.add_argument("--force", action="store_true", help="replace an existing output file")
    s.add_argument(
        "--no-simulate",
        action="store_true",
        help="do not re-simulate a lossy conversion on the tune's held-out set",
    )
    options.add_ros_name_args(s)
    s.set_defaults(func=functools.partial(run, assessors=tuple(assessors)))


def destination(path: str, force: bool) -> Path:
    """The ``-o`` file path, checked before anything slow."""
    from nsi_jax.robot_formats import check_destination

    p = Path(path).expanduser()
    check_destination(p, force)
    return p


def _read_canonical(path: Path) -> dict:
    from nsi_jax.files.gains_io import read_yaml

    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{path}: expected the canonical gains mapping (see nsi_jax.files.gains_io)"
        )
    return dict(data)


def run(args: argparse.Namespace, assessors: Sequence[str] = ()) -> int:
    """``nsi-jax export GAINS --format F -o FILE``."""
    from nsi_jax.files.gains_io import canonical_family, gains_from_dict
    from nsi_jax.robot_formats import format_module, write

    src = Path(args.gains).expanduser()
    out = destination(args.output, args.force)  # before anything slow
    format_module(args.format)
    data = _read_canonical(src)
    robot_name = args.robot or data.get("robot")
    if not isinstance(robot_name, str):
        raise ConfigError(f"{src}: robot: missing; the canonical file names its robot")
    robot = options.load_robot(robot_name)
    gains = gains_from_dict(data, robot, source=src)
    meta = data.get("meta") or {}
    side = meta.get("robot_side") if isinstance(meta.get("robot_side"), Mapping) else None
    robot = options.with_ros_names(_names_of_imported(robot, side), args)
    src_family, src_options = canonical_family(meta)
    same = bool(side and side.get("family") == args.format)
    if same:
        rsg, prior, notes = _as_imported(gains, robot, args, side, src_options)
    else:
        rsg, prior, notes = _converted(gains, robot, args, src_family, src_options)
    header = _header(src, robot, args.format, rsg, notes, meta)
    opts = {"strict": args.strict, "clip": args.clip, "prior_changes": prior}
    cost: list[str] = []
    converted = not same and src_family != args.format
    if converted and assessors and not getattr(args, "no_simulate", False):
        cost = _conversion_cost(assessors, meta, rsg, robot, opts)
    for line in cost:
        print(f"nsi-jax: {line}", file=sys.stderr)
    changes = write(out, rsg, robot, force=args.force, header=[*header, *cost], **opts)
    for c in changes:
        print(f"nsi-jax: warning: {c}", file=sys.stderr)
    for n in notes:
        if "merge" in n:  # the file does not load on its own: say so where it is seen
            print(f"nsi-jax: note: {n}", file=sys.stderr)
    print(
        f"wrote {out} ({args.format}, controller {rsg.controller_name}); "
        f"{len(changes)} change(s) listed in its header"
    )
    return 0


def _as_imported(gains, robot, args: argparse.Namespace, side: Mapping, src_options):
    """Gains already in the target's convention (``meta.robot_side``): written as read."""
    from nsi_jax.robot_formats import RobotSideGains, format_module

    mod = format_module(args.format)
    mod.check_robot(robot)
    rsg = RobotSideGains(
        gains=gains,
        family=args.format,
        options=src_options,
        controller_name=args.controller_name
        or side.get("controller_name")
        or mod.DEFAULT_CONTROLLER_NAME,
        extra={"params": dict(side.get("params") or {})},
    )
    notes = [f"gains already in {args.format}'s convention (meta.robot_side): no conversion"]
    return rsg, [], notes


def _converted(gains, robot, args: argparse.Namespace, src_family, src_options):
    """Gains converted to the target's convention: (robot-side gains, changes, notes)."""
    from nsi_jax.robot_formats import convert

    rsg, prior, notes = convert(
        gains,
        robot,
        args.format,
        source_family=src_family,
        source_options=src_options,
        controller_name=args.controller_name,
    )
    if src_family:
        notes = [f"source gains in {src_family}'s convention (canonical meta)", *notes]
    return rsg, prior, notes


def _header(src: Path, robot, family: str, rsg, notes: list[str], meta: Mapping) -> list[str]:
    """The robot file's header: provenance, notes, held-out figures, margins, and the canonical
    ``meta`` as one JSON line (nsi-jax check re-simulates the tune's held-out set from it)."""
    import nsi_jax
    from nsi_jax.robot_formats import header_lines
    from nsi_jax.robot_formats.provenance import provenance_line

    heldout = meta.get("heldout") if isinstance(meta.get("heldout"), Mapping) else None
    provenance = {k: v for k, v in meta.items() if k != "robot_side"}
    header = header_lines(
        version=nsi_jax.__version__,
        source=str(src.resolve()),
        robot=robot,
        family=family,
        controller_name=rsg.controller_name,
        posture=None,
        notes=notes,
        metrics=heldout,
    )
    header += margin_lines(meta.get("margins"))
    if provenance:
        header.append(provenance_line(provenance))
    return header


def _conversion_cost(assessors: Sequence[str], meta: Mapping, rsg, robot, opts: dict) -> list[str]:
    """The assessors' lines for the gains as they will be written (a dry run of
    :func:`nsi_jax.robot_formats.write` into a temporary folder, read back, so clipping is
    included)."""
    import importlib
    import tempfile

    from nsi_jax.robot_formats import read, write

    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "probe.yaml"
        write(probe, rsg, robot, **opts)
        written = read(probe, rsg.family, robot, controller_name=rsg.controller_name)
    lines: list[str] = []
    for name in assessors:
        module, fn = name.split(":")
        lines += getattr(importlib.import_module(module), fn)(meta, written, robot)
    return lines


def margin_lines(margins) -> list[str]:
    """Header lines for the robustness margins ``nsi-jax check --record`` stored in the
    canonical file's ``meta.margins`` (none if absent)."""
    if margins is None:
        return []
    _check_margins(margins)
    lim = margins.get("peak_limit_mm")
    crit = f"peak position error <= {lim:g} mm, no divergence" if lim is not None else ""
    if not margins.get("nominal_passes", False):
        return [f"robustness margins (nsi-jax check): FAIL at nominal conditions ({crit})"]
    limit = lambda flag: " (= search limit)" if flag else ""  # noqa: E731
    return [
        f"robustness margins (nsi-jax check, {margins.get('episodes')} held-out episodes, {crit}):",
        f"  extra delay: {margins.get('extra_delay_steps')} steps = "
        f"{margins.get('extra_delay_ms'):g} ms{limit(margins.get('extra_delay_at_search_limit'))}",
        f"  payload: {margins.get('payload_kg'):.2f} kg"
        f"{limit(margins.get('payload_at_search_limit'))}",
    ]


def _check_margins(margins) -> None:
    """The types of ``meta.margins`` as ``nsi-jax check --record`` writes them."""
    import math

    def fail(key: str, what: str) -> ConfigError:
        return ConfigError(
            f"meta.margins.{key}: expected {what}, got {margins.get(key)!r}; re-run "
            "`nsi-jax check --record` or remove meta.margins"
        )

    if not isinstance(margins, Mapping):
        raise ConfigError(
            f"meta.margins: expected the mapping `nsi-jax check --record` writes, got {margins!r}"
        )

    def number(key: str, integer: bool = False, optional: bool = False) -> None:
        v = margins.get(key)
        if v is None and optional:
            return
        kind = int if integer else (int, float)
        if isinstance(v, bool) or not isinstance(v, kind) or not math.isfinite(v):
            raise fail(key, "an integer" if integer else "a finite number")

    if not isinstance(margins.get("nominal_passes"), bool):
        raise fail("nominal_passes", "true or false")
    number("peak_limit_mm", optional=True)
    if margins["nominal_passes"]:
        number("episodes", integer=True, optional=True)
        number("extra_delay_steps", integer=True)
        number("extra_delay_ms")
        number("payload_kg")
        for key in ("extra_delay_at_search_limit", "payload_at_search_limit"):
            if not isinstance(margins.get(key, False), bool):
                raise fail(key, "true or false")


def _names_of_imported(robot, side: Mapping | None):
    """``robot`` with the joint names of the file the canonical gains were imported from (its
    ``joints``), so that a re-export keys joints as that file did."""
    joints = ((side or {}).get("params") or {}).get("joints")
    if (
        isinstance(joints, list)
        and len(joints) == robot.n
        and all(isinstance(j, str) for j in joints)
    ):
        from nsi_jax.errors import RobotModelError

        try:
            return robot.with_ros_names(tuple(joints))
        except RobotModelError:  # not n distinct names: keep robot.yaml's
            return robot
    return robot
