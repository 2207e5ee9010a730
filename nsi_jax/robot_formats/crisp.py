"""crisp_controllers (ROS 2) Cartesian impedance controller.

Keys (``<controller>: ros__parameters:``), from ``utiasDSL/crisp_controllers``
``src/cartesian_controller.yaml`` (generate_parameter_library definition, 2025 main branch) and
the null-space law in ``src/utils/nullspace_control.cpp``:

* ``task.k_pos_{x,y,z}`` [N/m], ``task.k_rot_{x,y,z}`` [Nm/rad]: per-axis stiffness, range
  0–5000, defaults 500 / 30.
* ``task.d_pos_*``, ``task.d_rot_*``: absolute damping [N s/m | Nm s/rad], range −1–5000;
  negative ⇒ ``2√K`` (default −1).
* ``nullspace.stiffness`` (0–500, default 1), ``nullspace.damping`` (−1–500, default −1;
  the code uses ``2√stiffness`` unless damping > 0), ``nullspace.weights.<joint>.value``
  (0–500, default 1): τ₀ = −stiffness·w ∘ (q − q₀) − damping·w ∘ q̇.
* ``nullspace.projector_type``: kinematic (default) | dynamic | none;
  ``nullspace.regularization`` (pseudo-inverse regularization, 1e-6–1e-4);
  ``nullspace.max_tau`` (default 5 Nm); ``max_delta_tau`` (default 0.5 Nm per step);
  ``task.error_clip.{x,y,z,rx,ry,rz}`` (defaults 0.1 m, 0.5 rad; per axis).

The rotation error is the log map (axis-angle), as ours: no factor. Other documented top-level
parameters (filters, topics, friction, ...) are passed through untouched.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from .common import Param, compare_line, f32, number, offdiag_line, scalar_of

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


def check_params(params: dict, robot, where: str) -> None:
    """Null-space weights must name the robot's joints (a wrong robot shows up here)."""
    prefix = "nullspace.weights."
    for key in params:
        if key.startswith(prefix):
            joint = key[len(prefix) :].rsplit(".value", 1)[0]
            if key != _weight_key(joint) or joint not in robot.joint_names:
                raise ConfigError(
                    f"{where}: '{key}': {joint!r} is not a joint of robot {robot.name!r} "
                    f"({', '.join(robot.joint_names)}); pass the robot these gains are for"
                )


def known_keys(robot) -> set[str]:
    return {*GAIN_KEYS, *OPTION_KEYS, *(_weight_key(j) for j in robot.joint_names)}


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
    derived = np.sqrt(np.maximum(k, 0.0)) * 2.0
    use_derived = abs(np.max(np.abs(d - derived) / np.maximum(derived, 1e-300))) <= 1e-6
    for i, key in enumerate(STIFFNESS_KEYS):
        params[key] = f32(k[i])
    for i, key in enumerate(DAMPING_KEYS):
        params[key] = -1.0 if use_derived else f32(d[i])
    if law.posture_dependent and not use_derived:
        notes.append("task damping written as absolute values at the conversion posture")
    # null space: K_i = s w_i, D_i = d w_i (d <= 0: 2 sqrt(s) w_i)
    Kn, Dn = law.K_null, law.D_null
    changes += offdiag_line(Kn, "null-space stiffness")
    changes += offdiag_line(Dn, "null-space damping")
    kn, dn = np.diagonal(Kn), np.diagonal(Dn)
    s = float(np.max(kn))
    w = kn / s if s > 0 else np.ones_like(kn)
    if np.all(w == 1.0) and rel_ok(dn, np.full_like(dn, 2 * np.sqrt(s))):
        dval = -1.0
        d_new = np.full_like(dn, 2 * np.sqrt(s))
    else:
        pos = w > 0
        dval = 0.0
        if np.any(pos) and np.any(dn[pos] > 0):  # one damping per unit weight: geometric mean
            dval, _ = scalar_of(dn[pos] / w[pos], "null-space damping per unit weight", "Nm s/rad")
        if dval <= 0:  # crisp reads damping <= 0 as "derive 2 sqrt(stiffness)"
            dval = -1.0
            d_new = 2 * np.sqrt(s) * w
        else:
            d_new = dval * w
    changes += compare_line("null-space damping (crisp: damping x weight)", d_new, dn, "Nm s/rad")
    params["nullspace.stiffness"] = f32(s)
    params["nullspace.damping"] = dval if dval < 0 else f32(dval)
    if not np.all(w == 1.0):
        for j, wi in zip(robot.joint_names, w, strict=True):
            params[_weight_key(j)] = f32(wi)
    params["nullspace.projector_type"] = law.projector
    if law.source == "nsi_jax" and law.projector == "dynamic":
        notes.append("nullspace.projector_type = dynamic: as nsi_jax's projector")
    return params, changes, notes


def rel_ok(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    den = np.where(np.abs(b) > 0, np.abs(b), 1.0)
    return bool(np.all(np.abs(a - b) / den <= 1e-6))


def options_to_params(options: dict, projector: str | None = None) -> tuple[dict, list[str]]:
    """crisp parameters of the law options (:data:`nsi_jax.families.OPTIONS`)."""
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


def from_params(params: dict, robot, where: str):
    """(Gains in crisp's convention, options) from the flat parameters."""
    from ..gains import Gains

    k = np.array([number(params, key, where) for key in STIFFNESS_KEYS])
    for key, v in zip(STIFFNESS_KEYS, k, strict=True):
        if v <= 0:
            raise ConfigError(f"{where}: '{key}' must be > 0 N/m | Nm/rad, got {v:g}")
    d = np.array([number(params, key, where, default=-1.0) for key in DAMPING_KEYS])
    if np.all(d < 0):
        D_task, task_mode = np.ones(6), "unit_mass"
    else:  # mixed: derived axes written out as 2 sqrt(K)
        D_task, task_mode = np.diag(np.where(d < 0, 2 * np.sqrt(k), d)), "absolute"
    s = number(params, "nullspace.stiffness", where)
    if s < 0:
        raise ConfigError(f"{where}: 'nullspace.stiffness' must be >= 0 Nm/rad, got {s:g}")
    dn = number(params, "nullspace.damping", where, default=-1.0)
    w = np.array([number(params, _weight_key(j), where, default=1.0) for j in robot.joint_names])
    if np.any(w < 0):
        bad = [j for j, x in zip(robot.joint_names, w, strict=True) if x < 0]
        raise ConfigError(f"{where}: 'nullspace.weights.{bad[0]}.value' must be >= 0")
    K_null = np.diag(s * w)
    if dn <= 0 and np.all(w == 1.0):
        D_null, null_mode = np.ones(robot.n), "unit_mass"
    else:
        D_null, null_mode = np.diag((dn if dn > 0 else 2 * np.sqrt(s)) * w), "absolute"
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


def limits(robot) -> dict[str, tuple[float, float, str]]:
    out = {p.key: (p.lo, p.hi, "crisp") for p in PARAMS}
    for j in robot.joint_names:
        out[_weight_key(j)] = (*WEIGHT_RANGE, "crisp")
    b = robot.gain_bounds
    for keys, bound in (
        (STIFFNESS_KEYS[:3], "translational_stiffness_N_per_m"),
        (STIFFNESS_KEYS[3:], "rotational_stiffness_Nm_per_rad"),
    ):
        if bound in b:
            for key in keys:
                lo, hi = out[key][:2]
                rlo, rhi = b[bound]
                out[key] = (max(lo, rlo), min(hi, rhi), f"{robot.name} robot.yaml gain_bounds")
    if "nullspace_stiffness_Nm_per_rad" in b:
        rlo, rhi = b["nullspace_stiffness_Nm_per_rad"]
        for j in robot.joint_names:  # the effective per-joint stiffness s * w_j
            out[f"nullspace stiffness of {j}"] = (rlo, rhi, f"{robot.name} robot.yaml gain_bounds")
    return out


def range_values(params: dict, robot) -> dict[str, float]:
    out = {k: params[k] for k in GAIN_KEYS if k in params}
    for j in robot.joint_names:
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
    for j in robot.joint_names:
        eff = values.get(f"nullspace stiffness of {j}")
        w = out.get(_weight_key(j), 1.0)
        if eff is not None and s > 0 and eff != s * w:
            out[_weight_key(j)] = f32(eff / s)
    return out
