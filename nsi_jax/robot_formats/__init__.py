"""Robot-side gain files: export canonical gains to a ROS 2 controller's YAML and import them back.

Formats (one module each, holding the controller's documented key names, ranges, defaults and
law facts): ``franka_ros2``, ``crisp``, ``cartesian_impedance_controller``.

* :func:`convert` — canonical :class:`nsi_jax.Gains` (of nsi_jax's default law, or of another
  family) → :class:`RobotSideGains` of a target family, with the list of what changed and by
  how much (scalar vs per-axis stiffness, derived damping, inertia-relative damping evaluated at
  a stated posture, projector) and the exact convention notes (e.g. franka_ros2's 2×).
* :func:`to_params` / :func:`from_params` — RobotSideGains ↔ the flat ``{dotted.key: value}``
  parameters of the file (pure; no jax compile; MuJoCo C for M, J at the posture).
* :func:`read` (file → RobotSideGains) and :func:`write` (validate: finite, SPD, the robot's
  ``gain_bounds`` and the controller's documented ranges; ``clip`` clamps and lists what moved;
  ``strict`` refuses any change; atomic write, never overwriting without ``force``; a refused or
  failed export leaves no file behind).

Re-simulating what the robot will do: ``nsi_jax.files.families.family_config(rsg.family,
rsg.options)`` with ``rsg.gains`` (see :mod:`nsi_jax.robot_formats.common`).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import yaml

from ..errors import ConfigError
from .common import FAMILIES, RobotSideGains, check_ranges, flatten, nest
from .declarations import as_declared, check_declared, per_joint_pattern
from .law import law_at_posture

__all__ = [
    "FAMILIES",
    "RobotSideGains",
    "convert",
    "format_module",
    "from_params",
    "header_lines",
    "read",
    "to_params",
    "write",
]


def format_module(family: str) -> ModuleType:
    """The module of ``family`` (one of :data:`FAMILIES`)."""
    if family not in FAMILIES:
        raise ConfigError(f"--format: unknown format {family!r}; choose one of {FAMILIES}")
    return importlib.import_module(f"{__name__}.{family}")


def _options_params(mod: ModuleType, options: Mapping | None) -> tuple[dict, list[str]]:
    """The format's parameters of the law options, except the projector type, which
    ``from_law`` writes from the law; the projector still decides where λ goes (crisp:
    ``operational_space_regularization`` for the dynamic projector)."""
    opts = dict(options or {})
    projector = opts.pop("nullspace_projector", None)
    return mod.options_to_params(opts, projector=projector)


def from_params(params: Mapping, family: str, robot, where: str = "parameters"):
    """(Gains in ``family``'s convention, options) from flat parameters; ConfigError names the
    key."""
    mod = format_module(family)
    if hasattr(mod, "check_params"):
        mod.check_params(params, robot, where)
    check_declared(params, family, _joint_names(mod, params, robot, where), where)
    gains, options = mod.from_params(dict(params), robot, where)
    try:
        gains.validate(robot.n)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    return gains, options


def _joint_names(mod: ModuleType, params: Mapping, robot, where: str) -> tuple[str, ...]:
    """The names a file keys per-joint parameters by (crisp: its ``joints``)."""
    if hasattr(mod, "file_joint_names"):
        return mod.file_joint_names(dict(params), robot, where)
    return tuple(robot.joint_names)


def _same_gains(a, b) -> bool:
    if a.task_damping != b.task_damping or a.null_damping != b.null_damping:
        return False
    return all(
        np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        for f in ("K_task", "D_task", "K_null", "D_null")
    )


def to_params(rsg: RobotSideGains, robot) -> tuple[dict, list[str], list[str]]:
    """Flat parameters of ``rsg`` for its family, the lossy changes and the exact notes.

    If ``rsg.extra["params"]`` (the parameters it was read or converted from) still give
    exactly ``rsg.gains`` and ``rsg.options``, those parameters are returned as they are (so
    export → import → export writes the same numbers and keeps non-gain settings).
    """
    mod = format_module(rsg.family)
    base = dict((rsg.extra or {}).get("params") or {})
    if base:
        try:
            g, o = from_params(base, rsg.family, robot)
        except ConfigError:
            g, o = None, None
        if g is not None and _same_gains(g, rsg.gains) and o == dict(rsg.options):
            return base, [], []
    law = law_at_posture(rsg.gains, robot, rsg.family, rsg.options)
    params, changes, notes = mod.from_law(law, robot)
    opts, ch = _options_params(mod, rsg.options)
    gain_like = set(mod.known_keys(robot))
    per_joint = per_joint_pattern(rsg.family)  # written anew for the robot's joints
    kept = {
        k: v
        for k, v in base.items()
        if k not in gain_like and not (per_joint and per_joint.match(k))
    }
    return {**kept, **params, **opts}, changes + ch, notes


def convert(
    gains,
    robot,
    family: str,
    *,
    source_family: str | None = None,
    source_options: Mapping | None = None,
    posture: np.ndarray | None = None,
    controller_name: str | None = None,
) -> tuple[RobotSideGains, list[str], list[str]]:
    """Canonical ``gains`` (of ``source_family``'s law; None = nsi_jax's default law) → the
    :class:`RobotSideGains` of ``family``, the lossy changes and the exact notes.

    Inertia-relative damping is converted at ``posture`` (default ``robot.q0``).
    """
    mod = format_module(family)
    mod.check_robot(robot)
    gains.validate(robot.n)
    law = law_at_posture(gains, robot, source_family, source_options, posture)
    params, changes, notes = mod.from_law(law, robot)
    opts, ch = _options_params(mod, source_options)
    params = {**params, **opts}
    fam_gains, options = mod.from_params(params, robot, f"{family} parameters")
    rsg = RobotSideGains(
        gains=fam_gains,
        family=family,
        options=options,
        controller_name=controller_name or mod.DEFAULT_CONTROLLER_NAME,
        extra={"params": params},
    )
    return rsg, changes + ch, notes


# ---------------------------------------------------------------------------------------------
# files


def _strip_namespace(data: Mapping) -> Mapping:
    """A ROS 2 parameter file may nest its nodes under a namespace key (``/**:``, ``/ns:``):
    one such key whose value holds the controllers is looked through."""
    if len(data) == 1:
        ((key, value),) = data.items()
        if isinstance(key, str) and key.startswith("/") and isinstance(value, Mapping):
            return value
    return data


def _select(data, where: str, controller_name: str | None) -> tuple[str, Mapping]:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping '<controller>: ros__parameters: ...'")
    data = _strip_namespace(data)
    if controller_name is not None:
        if controller_name not in data:
            raise ConfigError(
                f"{where}: no controller {controller_name!r} in the file (it has "
                f"{sorted(map(str, data))}); check --controller-name"
            )
        names = [controller_name]
    else:
        names = [
            k
            for k, v in data.items()
            if k != "controller_manager" and isinstance(v, Mapping) and "ros__parameters" in v
        ]
        if len(names) != 1:
            raise ConfigError(
                f"{where}: expected one '<controller>: ros__parameters:' entry, found "
                f"{names or 'none'}; pass --controller-name"
            )
    name = names[0]
    entry = data[name]
    if not isinstance(entry, Mapping) or "ros__parameters" not in entry:
        raise ConfigError(f"{where}: '{name}' has no 'ros__parameters' mapping")
    unknown = sorted(str(k) for k in entry if k != "ros__parameters")
    if unknown:
        raise ConfigError(f"{where}: '{name}': unknown key(s) {unknown}; only ros__parameters")
    params = entry["ros__parameters"]
    if not isinstance(params, Mapping):
        raise ConfigError(f"{where}: '{name}.ros__parameters' must be a mapping")
    return str(name), params


@dataclasses.dataclass(frozen=True)
class _Shape:
    """What reading needs of a robot when none is given: joint count, names, dtype."""

    name: str
    n: int
    joint_names: tuple[str, ...]
    dtype: Any = np.float32
    gain_bounds: Mapping = dataclasses.field(default_factory=dict)
    ros_joint_names: tuple[str, ...] | None = None
    ros_ee_frame: str | None = None


def _shape_from_file(params: Mapping, family: str, where: str) -> _Shape:
    if family == "franka_ros2":
        return _Shape("panda", 7, tuple(f"panda_joint{i}" for i in range(1, 8)))
    joints = params.get("joints")
    if isinstance(joints, list) and joints and all(isinstance(j, str) for j in joints):
        return _Shape("robot", len(joints), tuple(joints), ros_joint_names=tuple(joints))
    raise ConfigError(
        f"{where}: the file does not list its 'joints'; pass the robot (read(..., robot) / "
        "--robot) so the null-space gains get one entry per joint"
    )


def read(
    path: str | Path, family: str, robot=None, *, controller_name: str | None = None
) -> RobotSideGains:
    """Read a robot-side YAML file of ``family`` for ``robot`` (joint count, names, dtype).

    Without ``robot``: franka_ros2 files are for a 7-joint Franka arm; crisp and
    cartesian_impedance_controller files must list their ``joints`` (float32 gains).

    Raises:
      ConfigError: file missing, not YAML, unknown/missing key, wrong type, non-finite or
        negative value, invalid gains; the message starts with the path and names the key.
    """
    mod = format_module(family)
    if robot is not None:
        mod.check_robot(robot)
    from ..files.gains_io import read_yaml

    p = Path(path).expanduser()
    data = read_yaml(p, "file")
    name, tree = _select(data, str(p), controller_name)
    where = f"{p}: {name}.ros__parameters"
    params = flatten(tree, where)
    if robot is None:
        robot = _shape_from_file(params, family, where)
    gains, options = from_params(params, family, robot, where)
    return RobotSideGains(gains, family, options, name, extra={"params": params})


def header_lines(
    *,
    version: str,
    source: str,
    robot,
    family: str,
    controller_name: str,
    posture: np.ndarray | None,
    notes: Sequence[str] = (),
    metrics: Mapping | None = None,
) -> list[str]:
    """The provenance part of an exported file's header (without the '# ')."""
    q = robot.q0 if posture is None else posture
    lines = [
        f"nsi_jax {version} export (nsi-jax export); edit the gains in the canonical file",
        f"source: {source}",
        f"robot: {robot.name} (n={robot.n}, ee_site={robot.ee_site})",
        f"format: {family}; controller: {controller_name}",
        "conversion posture: q0 of the robot = ["
        + ", ".join(f"{x:.4g}" for x in np.asarray(q, dtype=float))
        + "] rad (inertia-relative damping and null-space inertia evaluated there)",
    ]
    if notes:
        lines.append("conversions (exact):")
        lines += [f"  - {n}" for n in notes]
    if metrics:
        lines.append("held-out metrics of the tune (canonical meta.heldout):")
        for k, v in metrics.items():
            lines.append(f"  {k}: {_compact(v)}")
    return lines


def _compact(v) -> str:
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k}: {_compact(x)}" for k, x in v.items()) + "}"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def check_destination(p: Path, force: bool) -> None:
    """Refuse an ``-o`` file path whose folder is missing or unwritable, a folder, or an
    existing file (unless ``force``)."""
    if not p.parent.is_dir():
        raise ConfigError(f"-o: folder '{p.parent}' does not exist; create it first")
    if p.is_dir():
        raise ConfigError(f"-o: '{p}' is a folder; give a file path")
    if p.exists() and not force:
        raise ConfigError(f"-o: '{p}' exists; choose another path or pass --force to replace it")
    if not os.access(p.parent, os.W_OK):
        raise ConfigError(f"-o: folder '{p.parent}' is not writable; choose another -o")


def write(
    path: str | Path,
    rsg: RobotSideGains,
    robot,
    *,
    strict: bool = False,
    clip: bool = False,
    force: bool = False,
    header: Sequence[str] = (),
    prior_changes: Sequence[str] = (),
) -> list[str]:
    """Validate ``rsg`` and write its family's YAML to ``path`` atomically; returns the
    changes (``prior_changes`` from :func:`convert`, what the format could not hold, what
    ``clip`` moved), which also go into the header.

    Raises:
      ConfigError: invalid gains, a value outside the robot's or the controller's range
        (without ``clip``), any change with ``strict``, an existing ``path`` without
        ``force``, an unwritable destination. Nothing is left behind on error.
    """
    from ..runtime.atomic import write_text

    mod = format_module(rsg.family)
    mod.check_robot(robot)
    p = Path(path).expanduser()
    check_destination(p, force)
    rsg.gains.validate(robot.n)
    params, changes, notes = to_params(rsg, robot)
    for k, v in params.items():
        if isinstance(v, float) and not np.isfinite(v):
            raise ConfigError(f"{rsg.family}: {k} = {v} is not finite; check the gains")
    values = mod.range_values(params, robot)
    moved = check_ranges(values, mod.limits(robot), clip, rsg.family)
    params = mod.apply_range_values(params, values, robot)
    joints = _joint_names(mod, params, robot, rsg.family)
    params = as_declared(params, rsg.family, joints)
    check_declared(params, rsg.family, joints, f"{rsg.family} file", writing=True)
    all_changes = [*prior_changes, *changes, *moved]
    if strict and all_changes:
        more = f" (and {len(all_changes) - 1} more)" if len(all_changes) > 1 else ""
        raise ConfigError(
            f"--strict: {rsg.family} cannot hold these gains exactly: {all_changes[0]}{more}; "
            "drop --strict to export with the changes listed"
        )
    lines = list(header)
    if notes:
        lines += ["notes:", *(f"  - {n}" for n in notes)]
    if all_changes:
        lines.append("changes (the target cannot hold the gains exactly):")
        lines += [f"  - {c}" for c in all_changes]
    else:
        lines.append("changes: none (the target holds the gains exactly)")
    text = "".join(f"# {ln}\n" for ln in lines)
    doc = {rsg.controller_name: {"ros__parameters": nest(params)}}
    text += yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, width=100)
    try:
        write_text(p, text, overwrite=force)
    except FileExistsError:
        raise ConfigError(
            f"-o: '{p}' exists; choose another path or pass --force to replace it"
        ) from None
    except OSError as e:
        raise ConfigError(f"-o: cannot write '{p}': {e.strerror or e}") from e
    return all_changes
