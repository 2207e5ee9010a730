"""``nsi-jax export`` and ``nsi-jax import`` (the parser lives in :mod:`nsi_jax.cli`).

``export``: canonical gains YAML → a robot-side controller's YAML (via :func:`convert` unless
the canonical file's ``meta.robot_side.family`` already is the target family, as after an
``import`` or a tune within that family), header with provenance and the list of changes,
which also go to stderr. ``import``: robot-side YAML → canonical gains YAML whose
``meta.robot_side`` keeps the family, controller name, options and the parameters as read, so a
later export to the same format writes the same numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

from ..errors import ConfigError

ASSESSORS: list[str] = []
"""``"module:function"`` names of ``f(meta, rsg, robot) -> list[str]`` that say what a lossy
conversion costs (the ``tuning`` package registers its re-simulation here; ``nsi_jax`` alone
does not simulate on export)."""

PROVENANCE_KEY = "nsi_jax_provenance: "
"""Header line (after '# ') holding the canonical file's ``meta`` as JSON (tuning.check reads
it back: spec, objective, settings, held-out metrics)."""


def _destination(path: str, force: bool) -> Path:
    from . import _check_destination

    p = Path(path).expanduser()
    _check_destination(p, force)
    return p


def _read_canonical(path: Path) -> dict:
    from ..gains_io import read_yaml

    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected the canonical gains mapping (see nsi_jax.gains_io)")
    return dict(data)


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


def with_ros_names(robot, args: argparse.Namespace):
    """``robot`` with the ROS names of ``--joint-names`` / ``--joint-prefix`` / ``--ee-frame``."""
    from ..errors import RobotModelError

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


def _names_of_imported(robot, side: Mapping | None):
    """``robot`` with the joint names of the file the canonical gains were imported from (its
    ``joints``), so that a re-export keys joints as that file did."""
    joints = ((side or {}).get("params") or {}).get("joints")
    if (
        isinstance(joints, list)
        and len(joints) == robot.n
        and all(isinstance(j, str) for j in joints)
    ):
        from ..errors import RobotModelError

        try:
            return robot.with_ros_names(tuple(joints))
        except RobotModelError:  # not n distinct names: keep robot.yaml's
            return robot
    return robot


def run_export(args: argparse.Namespace, load_robot) -> int:
    """``nsi-jax export GAINS --format F -o FILE``; ``load_robot(name)`` is the CLI's cached
    loader (errors name --robot)."""
    import nsi_jax
    from nsi_jax.gains_io import canonical_family, gains_from_dict

    from . import convert, format_module, header_lines, write

    src = Path(args.gains).expanduser()
    out = _destination(args.output, args.force)  # before anything slow
    format_module(args.format)
    data = _read_canonical(src)
    robot_name = args.robot or data.get("robot")
    if not isinstance(robot_name, str):
        raise ConfigError(f"{src}: robot: missing; the canonical file names its robot")
    robot = load_robot(robot_name)
    gains = gains_from_dict(data, robot, source=src)
    meta = data.get("meta") or {}
    side = meta.get("robot_side") if isinstance(meta.get("robot_side"), Mapping) else None
    robot = with_ros_names(_names_of_imported(robot, side), args)
    src_family, src_options = canonical_family(meta)
    if side and side.get("family") == args.format:
        from . import RobotSideGains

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
        prior: list[str] = []
        notes = [f"gains already in {args.format}'s convention (meta.robot_side): no conversion"]
    else:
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
    heldout = meta.get("heldout") if isinstance(meta.get("heldout"), Mapping) else None
    provenance = {k: v for k, v in meta.items() if k != "robot_side"}
    header = header_lines(
        version=nsi_jax.__version__,
        source=str(src.resolve()),
        robot=robot,
        family=args.format,
        controller_name=rsg.controller_name,
        posture=None,
        notes=notes,
        metrics=heldout,
    )
    header += margin_lines(meta.get("margins"))
    if provenance:  # one JSON line (nsi-jax check re-simulates the tune's held-out set from it)
        header.append(PROVENANCE_KEY + json.dumps(provenance, sort_keys=True, default=str))
    options = {"strict": args.strict, "clip": args.clip, "prior_changes": prior}
    cost: list[str] = []
    converted = not (side and side.get("family") == args.format) and src_family != args.format
    if converted and ASSESSORS and not getattr(args, "no_simulate", False):
        cost = _conversion_cost(meta, rsg, robot, options)
    for line in cost:
        print(f"nsi-jax: {line}", file=sys.stderr)
    changes = write(out, rsg, robot, force=args.force, header=[*header, *cost], **options)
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


def _conversion_cost(meta: Mapping, rsg, robot, options: dict) -> list[str]:
    """The registered assessors' lines for the gains as they will be written (a dry run of
    :func:`write` into a temporary folder, read back, so clipping is included)."""
    import importlib
    import tempfile

    from . import read, write

    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "probe.yaml"
        write(probe, rsg, robot, **options)
        written = read(probe, rsg.family, robot, controller_name=rsg.controller_name)
    lines: list[str] = []
    for name in ASSESSORS:
        module, fn = name.split(":")
        lines += getattr(importlib.import_module(module), fn)(meta, written, robot)
    return lines


def run_import(args: argparse.Namespace, load_robot) -> int:
    """``nsi-jax import FILE --format F -o gains.yaml``."""
    import nsi_jax
    from nsi_jax.gains_io import save_gains

    from . import format_module, read

    src = Path(args.file).expanduser()
    out = _destination(args.output, args.force)
    format_module(args.format)
    robot = with_ros_names(load_robot(args.robot), args)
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
