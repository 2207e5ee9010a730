"""crisp_controllers (ROS 2) ``CartesianController``: what its file holds and what it runs.

Keys (``<controller>: ros__parameters:``) and their declarations: :mod:`.declarations`
(``src/cartesian_controller.yaml`` at 0ea6f6d). What the controller does with them
(``setStiffnessAndDamping()`` and ``update()`` of ``src/cartesian_controller.cpp``, same commit):

* ``task.k_pos_{x,y,z}`` [N/m], ``task.k_rot_{x,y,z}`` [Nm/rad]: per-axis stiffness, *clamped*
  to [0, ``variable_max_stiffness.translational``] (default 900) and [0,
  ``variable_max_stiffness.rotational``] (default 60, declared bounds [0, 100]) before use;
* ``task.d_*``: damping [N s/m | Nm s/rad] if > 0, else ``2√k`` of the *unclamped* parameter
  (0 and −1 both mean "derive");
* null space: ``K_n = stiffness · w``, ``D_n = damping · w`` if damping > 0 else ``2√(K_n)``
  per joint, with ``w_i = nullspace.weights.<joint>.value`` keyed by the names in ``joints``
  (a weight under another name is ignored: the joint keeps weight 1);
* ``joints`` and ``end_effector_frame`` have no default: the file carries them (nsi_jax writes
  the robot's ``ros_joint_names`` / ``ros_ee_frame``) or is merged with a configuration that
  does; ``use_local_jacobian: true`` puts the gains and the error in the end-effector frame,
  which is the world-frame law only for isotropic translational and rotational blocks.

The rotation error is the log map (axis-angle), as ours: no factor. The other law options
(projector, regularization, torque-rate clamp, error clip, null torque clip, output filter,
Coriolis) are :data:`nsi_jax.files.families.OPTIONS`; every other declared parameter is passed
through as read.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from .common import Param, compare_line, f32, narrow, number, offdiag_line

FAMILY = "crisp"
DEFAULT_CONTROLLER_NAME = "cartesian_impedance_controller"
AXES = ("x", "y", "z")
PARAMS = (
    *(Param(f"task.k_pos_{a}", "N/m", 0.0, 5000.0, 500.0) for a in AXES),
    *(Param(f"task.k_rot_{a}", "Nm/rad", 0.0, 5000.0, 30.0) for a in AXES),
    *(Param(f"task.d_pos_{a}", "N s/m", -1.0, 5000.0, -1.0) for a in AXES),
    *(Param(f"task.d_rot_{a}", "Nm s/rad", -1.0, 5000.0, -1.0) for a in AXES),
    Param("nullspace.stiffness", "Nm/rad", 0.0, 500.0, 1.0),
    Param("nullspace.damping", "Nm s/rad", -1.0, 500.0, -1.0),
)
STIFFNESS_KEYS = tuple(f"task.k_{b}_{a}" for b in ("pos", "rot") for a in AXES)
DAMPING_KEYS = tuple(f"task.d_{b}_{a}" for b in ("pos", "rot") for a in AXES)
MAX_KEYS = ("variable_max_stiffness.translational", "variable_max_stiffness.rotational")
MAX_DEFAULT = (900.0, 60.0)
"""The stiffness clamps' defaults [N/m, Nm/rad]; the rotational one is declared within [0, 100]."""
MAX_HARD = (5000.0, 100.0)
"""The largest clamps the declarations allow [N/m, Nm/rad]: the effective stiffness limits."""
OPTION_KEYS = (
    "nullspace.projector_type",
    "nullspace.regularization",
    "operational_space_regularization",
    "nullspace.max_tau",
    "max_delta_tau",
    "limit_torques",
    *(f"task.error_clip.{a}" for a in ("x", "y", "z", "rx", "ry", "rz")),
    "limit_error",
    "filter.output_torque",
    "use_coriolis_compensation",
)
GAIN_KEYS = tuple(p.key for p in PARAMS)
PROJECTORS = ("kinematic", "dynamic", "none")
WEIGHT_RANGE = (0.0, 500.0)
# documented top-level names whose values are passed through (not interpreted)
SECTIONS = {
    "joints",
    "end_effector_frame",
    "base_frame",
    "use_operational_space",
    "operational_space_regularization",
    "noise",
    "use_friction",
    "use_coriolis_compensation",
    "use_gravity_compensation",
    "use_local_jacobian",
    "topics",
    "log",
    "filter",
    "limit_torques",
    "joint_limit_repulsion",
    "stop_commands",
    "friction",
    "variable_max_stiffness",
    "variable_stiffness",
    "enable_introspection",
}


def check_robot(robot) -> None:
    """Any arm: the null-space weights are keyed by the robot's joint names."""


def _weight_key(joint: str) -> str:
    return f"nullspace.weights.{joint}.value"


def ros_joint_names(robot) -> tuple[str, ...]:
    """The names the file keys joints by: robot.yaml's ``ros_joint_names``, else the MJCF's."""
    return getattr(robot, "ros_joint_names", None) or tuple(robot.joint_names)


def file_joint_names(params: dict, robot, where: str = "parameters") -> tuple[str, ...]:
    """The file's ``joints`` (one per arm joint, in the robot's order), else
    :func:`ros_joint_names`."""
    joints = params.get("joints")
    if joints is None:
        return ros_joint_names(robot)
    if (
        not isinstance(joints, list)
        or len(joints) != robot.n
        or not all(isinstance(j, str) and j for j in joints)
        or len(set(joints)) != len(joints)
    ):
        raise ConfigError(
            f"{where}: 'joints' must list the {robot.n} arm joints' names (robot "
            f"{robot.name!r}), got {joints!r}"
        )
    return tuple(joints)


def check_params(params: dict, robot, where: str) -> None:
    """Null-space weights must name the file's joints (a wrong robot shows up here)."""
    names = file_joint_names(params, robot, where)
    prefix = "nullspace.weights."
    for key in params:
        if key.startswith(prefix):
            joint = key[len(prefix) :].rsplit(".value", 1)[0]
            if key != _weight_key(joint) or joint not in names:
                raise ConfigError(
                    f"{where}: '{key}': {joint!r} is not one of the joints ({', '.join(names)}) "
                    f"of robot {robot.name!r}; crisp ignores a weight under another name. Set "
                    "'joints' in the file or ros_joint_names in robot.yaml"
                )


def known_keys(robot) -> set[str]:
    return {
        *GAIN_KEYS,
        *OPTION_KEYS,
        *MAX_KEYS,
        *(_weight_key(j) for j in ros_joint_names(robot)),
    }


def _rel_err(new: np.ndarray, old: np.ndarray) -> float:
    den = np.where(np.abs(old) > 0, np.abs(old), 1.0)
    return float(np.max(np.abs(new - old) / den)) if old.size else 0.0


def _null_damping(
    kn: np.ndarray, dn: np.ndarray, s: float, w: np.ndarray
) -> tuple[float, np.ndarray]:
    """crisp's ``nullspace.damping`` closest to ``dn`` (relative, worst joint) and the damping
    it gives: −1 (derive ``2√(s w_i)``) or one value d > 0 (``d w_i``)."""
    derived = 2.0 * np.sqrt(np.maximum(kn, 0.0))
    best = (-1.0, derived, _rel_err(derived, dn))
    pos = w > 0
    if np.any(pos) and np.all(dn[pos] > 0):  # one damping per unit weight: geometric mean
        d = float(np.exp(np.mean(np.log(dn[pos] / w[pos]))))
        if _rel_err(d * w, dn) < best[2]:
            best = (f32(d), d * w, _rel_err(d * w, dn))
    return best[0], best[1]


def from_law(law, robot) -> tuple[dict, list[str], list[str]]:
    """Flat parameters for ``law`` (:class:`LawAtPosture`), lossy changes, exact notes."""
    changes: list[str] = []
    notes: list[str] = []
    K, D = law.K_task, law.D_task
    changes += offdiag_line(K, "task stiffness")
    changes += offdiag_line(D, "task damping")
    k = np.diagonal(K)
    d = np.diagonal(D)
    params: dict = {}
    derived = 2.0 * np.sqrt(np.maximum(k, 0.0))
    for i, key in enumerate(STIFFNESS_KEYS):
        params[key] = f32(k[i])
    # crisp clamps each stiffness to variable_max_stiffness.* (default 900 / 60): raise the
    # clamp to what the gains need (a stiffness above the clamp's declared maximum is out of
    # range: refused, or clipped with --clip, by `limits`; apply_range_values follows it)
    for i, (key, dflt) in enumerate(zip(MAX_KEYS, MAX_DEFAULT, strict=True)):
        need = float(np.max(k[3 * i : 3 * i + 3]))
        if need > dflt:
            params[key] = f32(need)
            notes.append(
                f"{key} = {params[key]:g}: raised from its default {dflt:g} so that "
                "crisp does not clamp the stiffness written here"
            )
    for i, key in enumerate(DAMPING_KEYS):  # −1: crisp derives 2√k, exactly what is wanted
        same = abs(d[i] - derived[i]) <= 1e-6 * max(derived[i], 1e-300)
        params[key] = -1.0 if same else f32(d[i])
    if law.posture_dependent and any(params[key] != -1.0 for key in DAMPING_KEYS):
        notes.append("task damping written as absolute values at the conversion posture")
    # null space: K_i = s w_i; D_i = d w_i (d > 0) or 2 sqrt(s w_i)
    Kn, Dn = law.K_null, law.D_null
    changes += offdiag_line(Kn, "null-space stiffness")
    changes += offdiag_line(Dn, "null-space damping")
    kn, dn = np.diagonal(Kn), np.diagonal(Dn)
    s = float(np.max(kn))
    w = kn / s if s > 0 else np.ones_like(kn)
    dval, d_new = _null_damping(kn, dn, s, w)
    changes += compare_line(
        "null-space damping (crisp: damping x weight, or 2 sqrt(stiffness x weight))",
        d_new,
        dn,
        "Nm s/rad",
    )
    params["nullspace.stiffness"] = f32(s)
    params["nullspace.damping"] = dval
    names = ros_joint_names(robot)
    if not np.all(w == 1.0):
        for j, wi in zip(names, w, strict=True):
            params[_weight_key(j)] = f32(wi)
    params["nullspace.projector_type"] = law.projector
    if law.source == "nsi_jax" and law.projector == "dynamic":
        notes.append("nullspace.projector_type = dynamic: as nsi_jax's projector")
    params.update(_complete(robot, params, notes))
    return params, changes, notes


def _complete(robot, params: dict, notes: list[str]) -> dict:
    """The keys without a default that a loadable file needs, and the frame convention."""
    out: dict = {"joints": list(ros_joint_names(robot)), "use_local_jacobian": False}
    frame = getattr(robot, "ros_ee_frame", None)
    if frame:
        out["end_effector_frame"] = frame
    if not getattr(robot, "ros_joint_names", None):
        notes.append(
            "joints: the MJCF's joint names (robot.yaml has no ros_joint_names); pass "
            "--joint-names or --joint-prefix if the robot's ROS names differ"
        )
    if not frame:
        notes.append(
            "end_effector_frame not written (robot.yaml has no ros_ee_frame): merge this file "
            "with the robot's crisp configuration, or pass --ee-frame"
        )
    return out


def options_to_params(options: dict, projector: str | None = None) -> tuple[dict, list[str]]:
    """crisp parameters of the law options (:data:`nsi_jax.files.families.OPTIONS`)."""
    out: dict = {}
    changes: list[str] = []
    # the projector decides which regularization key λ goes to; it is written by from_law
    # (from the law), so callers pass it here separately from the options
    projector = projector or options.get("nullspace_projector", "kinematic")
    for key, value in options.items():
        if key == "nullspace_projector":
            out["nullspace.projector_type"] = value
        elif key == "pinv_damping":
            if value is None:
                continue
            reg = (
                "operational_space_regularization"
                if projector == "dynamic"
                else "nullspace.regularization"
            )
            out[reg] = f32(value)
        elif key == "max_delta_tau_Nm":
            if value is None:
                out["limit_torques"] = False
            else:
                out["max_delta_tau"] = f32(value)
        elif key in ("max_position_error_m", "max_rotation_error_rad"):
            names = ("x", "y", "z") if key == "max_position_error_m" else ("rx", "ry", "rz")
            if value is None:
                out["limit_error"] = False
                continue
            for a in names:
                out[f"task.error_clip.{a}"] = f32(value)
        elif key == "nullspace_max_tau_Nm" and value is not None:
            out["nullspace.max_tau"] = f32(value)
        elif key == "output_torque_filter" and value is not None:
            out["filter.output_torque"] = f32(value)
        elif key == "coriolis_compensation" and value is not None:
            out["use_coriolis_compensation"] = bool(value)
        elif value is not None:
            changes.append(f"option {key} = {value!r} has no crisp parameter; dropped")
    return out, changes


def _options(params: dict, where: str) -> dict:
    """The law options a crisp file sets (only those present)."""
    options: dict = {}
    projector = params.get("nullspace.projector_type", "kinematic")
    if "nullspace.projector_type" in params:
        if projector not in PROJECTORS:
            raise ConfigError(
                f"{where}: 'nullspace.projector_type' must be one of {PROJECTORS}, "
                f"got {projector!r}"
            )
        options["nullspace_projector"] = projector
    reg = (
        "operational_space_regularization" if projector == "dynamic" else "nullspace.regularization"
    )
    if reg in params:
        options["pinv_damping"] = number(params, reg, where)
    for flag in ("limit_torques", "limit_error", "use_coriolis_compensation"):
        if flag in params and not isinstance(params[flag], bool):
            raise ConfigError(f"{where}: '{flag}' must be true or false, got {params[flag]!r}")
    if params.get("limit_torques", True) is False:
        options["max_delta_tau_Nm"] = None
    elif "max_delta_tau" in params:
        options["max_delta_tau_Nm"] = number(params, "max_delta_tau", where)
    for opt, names in (
        ("max_position_error_m", ("x", "y", "z")),
        ("max_rotation_error_rad", ("rx", "ry", "rz")),
    ):
        if params.get("limit_error", True) is False:
            options[opt] = None
            continue
        keys = [f"task.error_clip.{a}" for a in names if f"task.error_clip.{a}" in params]
        if keys:
            vals = sorted({number(params, k, where) for k in keys})
            if len(vals) > 1:
                raise ConfigError(
                    f"{where}: task.error_clip per-axis values {vals} differ; nsi_jax models one "
                    f"clip for {names}: set them equal"
                )
            options[opt] = vals[0]
    if "nullspace.max_tau" in params:
        options["nullspace_max_tau_Nm"] = number(params, "nullspace.max_tau", where)
    if "filter.output_torque" in params:
        options["output_torque_filter"] = number(params, "filter.output_torque", where)
    if "use_coriolis_compensation" in params:
        options["coriolis_compensation"] = params["use_coriolis_compensation"]
    return options


def _isotropic_blocks(k: np.ndarray, d: np.ndarray) -> bool:
    return all(np.all(v[sl] == v[sl][0]) for v in (k, d) for sl in (slice(0, 3), slice(3, 6)))


def from_params(params: dict, robot, where: str):
    """(Gains the controller runs, in crisp's convention; options) from the flat parameters:
    stiffness after crisp's clamp, damping from the parameters as written (module docstring)."""
    from ..law.gains import Gains

    k_param = np.array([number(params, key, where) for key in STIFFNESS_KEYS])
    for key, v in zip(STIFFNESS_KEYS, k_param, strict=True):
        if v <= 0:
            raise ConfigError(f"{where}: '{key}' must be > 0 N/m | Nm/rad, got {v:g}")
    k_max = np.repeat(
        [
            number(params, key, where, default=dflt)
            for key, dflt in zip(MAX_KEYS, MAX_DEFAULT, strict=True)
        ],
        3,
    )
    k = np.minimum(k_param, k_max)  # setStiffnessAndDamping() clamps; damping uses k_param
    d = np.array([number(params, key, where, default=-1.0) for key in DAMPING_KEYS])
    D = np.where(d > 0, d, 2.0 * np.sqrt(k_param))
    if params.get("use_local_jacobian", False) is True and not _isotropic_blocks(k, D):
        raise ConfigError(
            f"{where}: 'use_local_jacobian: true' with per-axis gains that differ: the gains then "
            "act along the end-effector axes, which nsi_jax does not simulate; set it to false, "
            "or give the three translational and the three rotational axes equal gains"
        )
    if np.all(d <= 0) and np.array_equal(k, k_param):
        D_task, task_mode = np.ones(6), "unit_mass"
    else:
        D_task, task_mode = np.diag(D), "absolute"
    s = number(params, "nullspace.stiffness", where)
    if s < 0:
        raise ConfigError(f"{where}: 'nullspace.stiffness' must be >= 0 Nm/rad, got {s:g}")
    dn = number(params, "nullspace.damping", where, default=-1.0)
    names = file_joint_names(params, robot, where)
    w = np.array([number(params, _weight_key(j), where, default=1.0) for j in names])
    if np.any(w < 0):
        bad = [j for j, x in zip(names, w, strict=True) if x < 0]
        raise ConfigError(f"{where}: '{_weight_key(bad[0])}' must be >= 0")
    K_null = np.diag(s * w)
    if dn <= 0:  # 2 sqrt(s w_i) per joint: unit-mass damping, ratio 1
        D_null, null_mode = np.ones(robot.n), "unit_mass"
    else:
        D_null, null_mode = np.diag(dn * w), "absolute"
    options = _options(params, where)
    import jax.numpy as jnp

    gains = Gains(
        K_task=jnp.asarray(np.diag(k), robot.dtype),
        D_task=jnp.asarray(D_task, robot.dtype),
        K_null=jnp.asarray(K_null, robot.dtype),
        D_null=jnp.asarray(D_null, robot.dtype),
        task_damping=task_mode,
        null_damping=null_mode,
    )
    return gains, options


def stiffness_limits(robot) -> dict[str, tuple[tuple[float, float], tuple[str, str]]]:
    """Effective (low, high) of the tunable stiffnesses and the source of each side:
    ``translational`` [N/m], ``rotational`` [Nm/rad] (the clamp's declared maximum: 100),
    ``nullspace`` [Nm/rad] (stiffness × weight), each narrowed by the robot's gain_bounds."""
    ours = {
        "translational": ((0.0, MAX_HARD[0]), "crisp task.k_pos / variable_max_stiffness"),
        "rotational": ((0.0, MAX_HARD[1]), "crisp variable_max_stiffness.rotational maximum"),
        "nullspace": ((0.0, 500.0), "crisp nullspace.stiffness"),
    }
    return {k: narrow(*lim, robot, k) for k, lim in ours.items()}


def limits(robot) -> dict[str, tuple]:
    out: dict[str, tuple] = {p.key: (p.lo, p.hi, "crisp") for p in PARAMS}
    for j in ros_joint_names(robot):
        out[_weight_key(j)] = (*WEIGHT_RANGE, "crisp")
    eff = stiffness_limits(robot)
    for keys, kind in ((STIFFNESS_KEYS[:3], "translational"), (STIFFNESS_KEYS[3:], "rotational")):
        (lo, hi), src = eff[kind]
        for key in keys:
            out[key] = (lo, hi, src)
    (lo, hi), src = eff["nullspace"]
    for j in ros_joint_names(robot):  # the effective per-joint stiffness s * w_j
        out[f"nullspace stiffness of {j}"] = (lo, hi, src)
    return out


def range_values(params: dict, robot) -> dict[str, float]:
    out = {k: params[k] for k in GAIN_KEYS if k in params}
    for j in ros_joint_names(robot):
        if _weight_key(j) in params:
            out[_weight_key(j)] = params[_weight_key(j)]
        w = params.get(_weight_key(j), 1.0)
        out[f"nullspace stiffness of {j}"] = params["nullspace.stiffness"] * w
    return out


def apply_range_values(params: dict, values: dict[str, float], robot) -> dict:
    """Write clipped values back (an effective per-joint stiffness clip moves its weight)."""
    out = dict(params)
    for k, v in values.items():
        if k in out:
            out[k] = v
    s = out["nullspace.stiffness"]
    for j in ros_joint_names(robot):
        eff = values.get(f"nullspace stiffness of {j}")
        w = out.get(_weight_key(j), 1.0)
        if eff is not None and s > 0 and eff != s * w:
            out[_weight_key(j)] = f32(eff / s)
    for i, key in enumerate(MAX_KEYS):  # a clamp raised for a stiffness that was clipped
        if key in out and out[key] > MAX_HARD[i]:
            out[key] = f32(max(MAX_HARD[i], *(out[k] for k in STIFFNESS_KEYS[3 * i : 3 * i + 3])))
    return out
