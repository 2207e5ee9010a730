"""The robot-side controllers' parameter declarations, transcribed: name, type, default, bounds.

A ROS 2 controller declares each parameter with a type, a default (or none: the parameter is
required) and, through generate_parameter_library, validators; a file whose value has the wrong
type or lies outside a validator's bounds makes the controller refuse to configure, and a key
that names no declared parameter is ignored without a word. :func:`check_declared` applies the
same rules before a file is written (and when one is read), so what nsi_jax writes is what
the controller loads.

Transcribed from (facts only):

* ``crisp``: utiasDSL/crisp_controllers ``src/cartesian_controller.yaml`` at 0ea6f6d
  (the ``CartesianController`` the learnsyslab fork at 42810e9 also ships).
* ``cartesian_impedance_controller``: matthias-mayr/Cartesian-Impedance-Controller
  ``src/cartesian_impedance_controller_parameters.yaml`` at 05bac87 (ROS 2 branch).
* ``franka_ros2``: frankarobotics/franka_ros2
  ``franka_example_controllers/src/fr3/cartesian_impedance_example_controller.cpp`` at 669f125
  (``auto_declare`` in ``on_init``: no validators; the stiffnesses must be finite and >= 0).

``Declared.default`` None means "no default: the controller needs it from the file or the
configuration it is merged with". Types: ``double`` (a YAML float: ROS 2 refuses an integer for
a double parameter), ``bool``, ``string``, ``string_array``, ``double_array``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from ..errors import ConfigError

SOURCES: dict[str, str] = {
    "crisp": "utiasDSL/crisp_controllers src/cartesian_controller.yaml @ 0ea6f6d",
    "cartesian_impedance_controller": (
        "matthias-mayr/Cartesian-Impedance-Controller "
        "src/cartesian_impedance_controller_parameters.yaml @ 05bac87"
    ),
    "franka_ros2": (
        "frankarobotics/franka_ros2 franka_example_controllers/src/fr3/"
        "cartesian_impedance_example_controller.cpp @ 669f125"
    ),
}


@dataclasses.dataclass(frozen=True)
class Declared:
    """One declared parameter: dotted name (``<joint>`` stands for each joint name), type,
    default (None: required), closed bounds (None: unbounded), allowed values, read-only."""

    name: str
    type: str
    default: Any = None
    bounds: tuple[float, float] | None = None
    one_of: tuple[str, ...] | None = None
    read_only: bool = False


def _d(name, default, bounds=None):
    return Declared(name, "double", default, bounds)


def _b(name, default):
    return Declared(name, "bool", default)


def _s(name, default, one_of=None):
    return Declared(name, "string", default, one_of=one_of)


_XYZ = ("x", "y", "z")
_CRISP_LOG = (
    "enabled",
    "robot_state",
    "control_values",
    "limits",
    "controller_parameters",
    "computed_torques",
    "dynamic_params",
    "timing",
)
_CRISP_FRICTION = {
    "fp1": [0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489],
    "fp2": [5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336],
    "fp3": [0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526],
}

DECLARATIONS: dict[str, tuple[Declared, ...]] = {
    "crisp": (
        Declared("joints", "string_array"),
        _s("end_effector_frame", None),
        _s("base_frame", ""),
        _b("use_operational_space", False),
        _d("operational_space_regularization", 0.01, (0.001, 1.0)),
        *(_d(f"task.k_pos_{a}", 500.0, (0.0, 5000.0)) for a in _XYZ),
        *(_d(f"task.d_pos_{a}", -1.0, (-1.0, 5000.0)) for a in _XYZ),
        *(_d(f"task.k_rot_{a}", 30.0, (0.0, 5000.0)) for a in _XYZ),
        *(_d(f"task.d_rot_{a}", -1.0, (-1.0, 5000.0)) for a in _XYZ),
        *(_d(f"task.error_clip.{a}", 0.1) for a in _XYZ),
        *(_d(f"task.error_clip.r{a}", 0.5) for a in _XYZ),
        _d("nullspace.stiffness", 1.0, (0.0, 500.0)),
        _d("nullspace.damping", -1.0, (-1.0, 500.0)),
        _d("nullspace.weights.<joint>.value", 1.0, (0.0, 500.0)),
        _d("nullspace.regularization", 1e-6, (1e-6, 1e-4)),
        _s("nullspace.projector_type", "kinematic", ("kinematic", "dynamic", "none")),
        _d("nullspace.max_tau", 5.0),
        _b("noise.add_random_noise", False),
        _d("noise.amplitude", 0.0, (0.0, 10.0)),
        _b("use_friction", False),
        _b("use_coriolis_compensation", False),
        _b("use_gravity_compensation", False),
        _b("use_local_jacobian", False),
        _s("topics.target_pose", "target_pose"),
        _s("topics.target_joint", "target_joint"),
        _s("topics.target_wrench", "target_wrench"),
        *(_b(f"log.{k}", False) for k in _CRISP_LOG),
        _d("filter.target_pose", 0.1, (0.1, 1.0)),
        _d("filter.q", 0.5, (0.0, 1.0)),
        _d("filter.dq", 0.5, (0.0, 1.0)),
        _d("filter.q_ref", 0.5, (0.0, 1.0)),
        _d("filter.output_torque", 0.5, (0.0, 1.0)),
        _b("limit_error", True),
        _b("limit_torques", True),
        _b("joint_limit_repulsion.enabled", True),
        _d("joint_limit_repulsion.safe_range", 0.1, (0.01, 1.0)),
        _d("joint_limit_repulsion.max_torque", 5.0, (0.0, 50.0)),
        _d("max_delta_tau", 0.5),
        _b("stop_commands", False),
        *(Declared(f"friction.{k}", "double_array", v) for k, v in _CRISP_FRICTION.items()),
        _d("variable_max_stiffness.translational", 900.0, (0.0, 5000.0)),
        _d("variable_max_stiffness.rotational", 60.0, (0.0, 100.0)),
        _d("variable_max_stiffness.cross", 500.0, (0.0, 5000.0)),
        _b("variable_stiffness.enabled", False),
        _s("variable_stiffness.topic", "target_stiffness"),
        _b("enable_introspection", False),
    ),
    "cartesian_impedance_controller": (
        _d("delta_tau_max", 1.0, (0.0, 1.0)),
        _s("wrench_ee_frame", ""),
        _d("update_frequency", 500.0, (200.0, 1000.0)),
        _s("end_effector", ""),
        *(_d(f"damping.translation.{a}", 1.0, (0.0, 1.0)) for a in _XYZ),
        *(_d(f"damping.rotation.{a}", 1.0, (0.0, 1.0)) for a in _XYZ),
        _d("damping.nullspace_damping", 1.0, (0.0, 1.0)),
        _b("damping.update_damping_factors", False),
        *(_d(f"stiffness.translation.{a}", 200.0, (0.0, 2000.0)) for a in _XYZ),
        *(_d(f"stiffness.rotation.{a}", 20.0, (0.0, 300.0)) for a in _XYZ),
        _d("stiffness.nullspace_stiffness", 10.0, (0.0, 50.0)),
        _b("stiffness.update_stiffness", False),
        _b("wrench.apply_wrench", False),
        *(_d(f"wrench.force_{a}", 0.0, (-30.0, 30.0)) for a in _XYZ),
        *(_d(f"wrench.torque_{a}", 0.0, (-10.0, 10.0)) for a in _XYZ),
        *(_d(f"filtering.{k}", 0.1, (0.0, 1.0)) for k in ("nullspace", "stiffness", "pose")),
        _d("filtering.wrench", 0.1, (0.0, 1.0)),
        Declared("joints", "string_array", [], read_only=True),
        *(_b(f"verbosity.{k}", False) for k in ("verbose_print", "tf_frames", "state_msgs")),
    ),
    "franka_ros2": (
        _s("robot_type", "fr3"),
        _s("arm_prefix", ""),
        _s("arm_id", ""),
        _d("nullspace_stiffness", 20.0, (0.0, math.inf)),
        _d("translational_stiffness", 150.0, (0.0, math.inf)),
        _d("rotational_stiffness", 10.0, (0.0, math.inf)),
    ),
}


def declarations(family: str, joint_names: Sequence[str] = ()) -> dict[str, Declared]:
    """``{dotted name: Declared}`` of ``family``, per-joint entries expanded for
    ``joint_names``."""
    out: dict[str, Declared] = {}
    for d in DECLARATIONS[family]:
        if "<joint>" in d.name:
            for j in joint_names:
                name = d.name.replace("<joint>", j)
                out[name] = dataclasses.replace(d, name=name)
        else:
            out[d.name] = d
    return out


def per_joint_pattern(family: str) -> re.Pattern | None:
    """Regex of the family's per-joint keys (group 1: the joint name), or None."""
    for d in DECLARATIONS[family]:
        if "<joint>" in d.name:
            head, tail = (re.escape(p) for p in d.name.split("<joint>"))
            return re.compile(f"^{head}(.+){tail}$")
    return None


def required(family: str) -> tuple[str, ...]:
    """Declared names with no default: a file must carry them (or be merged with a config
    that does)."""
    return tuple(d.name for d in DECLARATIONS[family] if d.default is None)


def as_declared(params: Mapping[str, Any], family: str, joint_names: Sequence[str]) -> dict:
    """``params`` with integers given for double (or double-array) parameters written as
    floats, as ROS 2 needs them; nothing else changes."""
    decl = declarations(family, joint_names)
    out = dict(params)
    for key, v in params.items():
        d = decl.get(key)
        if d is None or isinstance(v, bool):
            continue
        if d.type == "double" and isinstance(v, int):
            out[key] = float(v)
        elif d.type == "double_array" and isinstance(v, list):
            out[key] = [
                float(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v
            ]
    return out


def _type_ok(d: Declared, v: Any, strict_double: bool) -> bool:
    if d.type == "double":
        if isinstance(v, bool):
            return False
        return isinstance(v, float) or (not strict_double and isinstance(v, int))
    if d.type == "bool":
        return isinstance(v, bool)
    if d.type == "string":
        return isinstance(v, str)
    if d.type == "string_array":
        return isinstance(v, list) and all(isinstance(x, str) for x in v)
    if d.type == "double_array":
        return isinstance(v, list) and all(
            isinstance(x, float | int) and not isinstance(x, bool) for x in v
        )
    raise AssertionError(d.type)


def check_declared(
    params: Mapping[str, Any],
    family: str,
    joint_names: Sequence[str],
    where: str,
    *,
    writing: bool = False,
) -> None:
    """Refuse what the controller would refuse to load: a value of the wrong type, outside
    a validator's bounds or allowed values, or a key it does not declare.

    ``writing=True`` (an export): doubles must be floats (ROS 2 refuses an integer for a
    double parameter). Reading a file accepts integers for doubles, as YAML users write them.

    Raises:
      ConfigError: naming the key, the rule and the source of the declaration.
    """
    decl = declarations(family, joint_names)
    src = SOURCES[family]
    for key, v in params.items():
        d = decl.get(key)
        if d is None:
            pat = per_joint_pattern(family)
            m = pat.match(key) if pat else None
            hint = (
                f"; {m.group(1)!r} is not in the joints {list(joint_names)}"
                if m
                else "; check the spelling"
            )
            raise ConfigError(f"{where}: unknown parameter '{key}' for {family} ({src}){hint}")
        if not _type_ok(d, v, writing):
            what = {"double": "a number", "bool": "true or false", "string": "a string"}
            raise ConfigError(
                f"{where}: '{key}' must be {what.get(d.type, d.type)} ({d.type} in {src}), "
                f"got {v!r}" + ("; write it as a float, e.g. 1.0" if d.type == "double" else "")
            )
        if d.type == "double":
            if not math.isfinite(float(v)):
                raise ConfigError(f"{where}: '{key}' must be finite, got {v!r}")
            if d.bounds is not None and not (d.bounds[0] <= float(v) <= d.bounds[1]):
                lo, hi = d.bounds
                raise ConfigError(
                    f"{where}: '{key}' = {v!r} is outside the bounds [{lo:g}, {hi:g}] the "
                    f"controller declares ({src}): it would refuse to load the file"
                )
        if d.one_of is not None and v not in d.one_of:
            raise ConfigError(f"{where}: '{key}' must be one of {list(d.one_of)}, got {v!r}")
