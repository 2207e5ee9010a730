"""Robot models: ``load_robot(name | path) -> Robot``.

A :class:`Robot` is static (never traced): the compiled ``mujoco.MjModel``, its ``mjx.Model``,
the end-effector site, joint limits, the nominal posture ``q0`` and the gain bounds a robot-side
controller accepts. Built-in robots live in ``assets/<name>/robot.yaml`` (shipped in the wheel as
``nsi_jax.assets``); any MJCF file, or a folder holding a ``robot.yaml``, works too. The plant is
built from the file by :mod:`nsi_jax.plant.robot_plant` (arm chain only, the model's
actuators deleted, other joints held, contacts off); ``Robot.report`` records what was done.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import yaml

from ..errors import RobotFileNotFoundError, RobotModelError
from ..runtime.config import safe_load
from ._mjx import mjx
from .robot_plant import LoadReport, Plant, build_plant, manipulability

TASK_DIM = 6
"""m: task-space dimension (position + orientation)."""

_METADATA_KEYS = {
    "name",
    "description",
    "model",
    "ee_site",
    "ee",
    "ee_offset_m",
    "joints",
    "contacts",
    "q0_rad",
    "torque_limits_Nm",
    "velocity_limits_rad_s",
    "gain_bounds",
    "ros_joint_names",
    "ros_ee_frame",
    "sources",
}
_GAIN_BOUND_KEYS = {
    "translational_stiffness_N_per_m",
    "rotational_stiffness_Nm_per_rad",
    "nullspace_stiffness_Nm_per_rad",
}


def assets_dir() -> Path:
    """Folder of the built-in robots (inside the installed wheel, or the source checkout)."""
    try:
        from importlib.resources import files

        p = Path(str(files("nsi_jax.assets")))
        if p.is_dir() and any(p.glob("*/robot.yaml")):
            return p
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parents[2] / "assets"


def builtin_robots() -> tuple[str, ...]:
    """Names of the robots shipped with nsi_jax, e.g. ``("iiwa14", "panda")``."""
    return tuple(sorted(p.parent.name for p in assets_dir().glob("*/robot.yaml")))


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot. Static: hashable by identity, safe to close over in ``jax.jit``.

    Attributes:
      name: robot name.
      mj_model: compiled MuJoCo model (C API, float64).
      mjx_model: the same model on the JAX side (float32 unless loaded with ``dtype=float64``).
      ee_site: end-effector site name; ``ee_site_id``/``ee_body_id`` its MuJoCo ids.
      n: number of joints (= nq = nv; hinge and slide joints only).
      joint_names: joint names in qpos order.
      q0: nominal posture (n,) [rad or m].
      torque_limits: (n,) [Nm or N], symmetric ``|τ_i| <= torque_limits[i]``.
      velocity_limits: (n,) [rad/s or m/s].
      q_limits: (n, 2) joint ranges [rad or m] (``-inf, inf`` where unlimited).
      gain_bounds: robot-side gain bounds, ``{key: (low, high)}``.
      path: the MJCF file.
      metadata: the raw ``robot.yaml`` mapping (empty for a bare MJCF).
      report: :class:`~nsi_jax.plant.robot_plant.LoadReport` of how the plant was built.
    """

    name: str
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    ee_site: str
    ee_site_id: int
    ee_body_id: int
    n: int
    joint_names: tuple[str, ...]
    q0: np.ndarray
    torque_limits: np.ndarray
    velocity_limits: np.ndarray
    q_limits: np.ndarray
    gain_bounds: Mapping[str, tuple[float, float]]
    path: Path
    metadata: Mapping[str, Any]
    # Static tree data for the closed-form gravity term (see dynamics.gravity_torque).
    subtree_matrix: np.ndarray  # (nbody, nbody): [b, c] = 1 if body c is in the subtree of b
    dof_is_hinge: np.ndarray  # (n,) bool; False means slide
    dof_body: np.ndarray  # (n,) body id of each dof
    data_template: mjx.Data  # a zero mjx.Data matching mjx_model (same dtype)
    report: LoadReport | None = None  # what load_robot understood and changed (robot inspect)

    @property
    def r(self) -> int:
        """Degree of redundancy ``n - 6``."""
        return self.n - TASK_DIM

    @property
    def ros_joint_names(self) -> tuple[str, ...] | None:
        """The arm joints' names on the robot's ROS side (``robot.yaml`` ``ros_joint_names``,
        in :attr:`joint_names` order), which robot-side controllers key per-joint gains by;
        None where robot.yaml does not give them."""
        names = self.metadata.get("ros_joint_names")
        return tuple(names) if names else None

    @property
    def ros_ee_frame(self) -> str | None:
        """The end-effector frame's name on the ROS side (``robot.yaml`` ``ros_ee_frame``: the
        URDF frame at :attr:`ee_site`), or None."""
        return self.metadata.get("ros_ee_frame") or None

    def with_ros_names(
        self, joint_names: tuple[str, ...] | None = None, ee_frame: str | None = None
    ) -> Robot:
        """The same robot with its ROS joint names and/or end-effector frame replaced."""
        meta = dict(self.metadata)
        if joint_names is not None:
            meta["ros_joint_names"] = list(joint_names)
        if ee_frame is not None:
            meta["ros_ee_frame"] = ee_frame
        _check_ros_names(meta, self.n, "ROS names")
        return dataclasses.replace(self, metadata=meta)

    @property
    def dtype(self) -> jnp.dtype:
        """Floating dtype of ``mjx_model`` (float32 or float64)."""
        return self.mjx_model.opt.timestep.dtype

    @property
    def dt(self) -> float:
        """Physics timestep [s]."""
        return float(self.mj_model.opt.timestep)

    def astype(self, dtype: Any) -> Robot:
        """The same robot with ``mjx_model`` in ``dtype``. float64 needs ``jax_enable_x64``."""
        dtype = jnp.dtype(dtype)
        if dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
            raise RobotModelError(
                "dtype float64 needs 64-bit JAX: wrap the call in `with jax.enable_x64(True):` "
                "or set JAX_ENABLE_X64=1"
            )
        m = _put_model(self.mj_model, dtype)
        return dataclasses.replace(self, mjx_model=m, data_template=_make_data(m))

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n={self.n}, ee_site={self.ee_site!r}, "
            f"dtype={self.dtype}, path='{self.path}')"
        )


def _cast_floats(tree: Any, dtype: Any) -> Any:
    def cast(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def _put_model(mj_model: mujoco.MjModel, dtype: Any) -> mjx.Model:
    # this process's first device (MJX's default, jax.devices()[0], belongs to process 0 in a
    # jax.distributed run; on one process they are the same device)
    return _cast_floats(mjx.put_model(mj_model, device=jax.local_devices()[0]), dtype)


def _make_data(model: mjx.Model) -> mjx.Data:
    """Zero data in the model's dtype (``mjx.make_data`` follows the x64 flag instead)."""
    data = mjx.make_data(model, device=jax.local_devices()[0])
    return _cast_floats(data, model.opt.timestep.dtype)


def _resolve(name_or_path: str | Path) -> tuple[Path, dict[str, Any]]:
    """Return (mjcf path, metadata) for a built-in name, a robot.yaml, a folder or an .xml."""
    s = str(name_or_path)
    p = Path(s).expanduser()
    looks_like_path = p.suffix in (".xml", ".yaml", ".yml") or "/" in s or "\\" in s or p.exists()
    if not looks_like_path:
        known = builtin_robots()
        if s not in known:
            raise RobotModelError(
                f"unknown robot {s!r}; built-in robots: {', '.join(known)}. "
                "Or pass the path of an MJCF .xml file or of a folder holding robot.yaml."
            )
        p = assets_dir() / s
    if p.is_dir():
        meta_path = p / "robot.yaml"
        if not meta_path.is_file():
            xmls = sorted(x.name for x in p.glob("*.xml"))
            raise RobotFileNotFoundError(
                f"folder '{p}' has no robot.yaml; pass one of its MJCF files directly "
                f"({', '.join(xmls) or 'none found'}) with ee_site=..."
            )
        p = meta_path
    if not p.exists():
        raise RobotFileNotFoundError(f"robot model file '{p}' does not exist; check the path")
    if p.suffix in (".yaml", ".yml"):
        meta = _load_metadata(p)
        xml = (p.parent / meta["model"]).resolve()
        if not xml.is_file():
            raise RobotFileNotFoundError(
                f"'{p}': field 'model' names '{meta['model']}', which does not exist next to it"
            )
        return xml, meta
    return p.resolve(), {}


def _load_metadata(path: Path) -> dict[str, Any]:
    try:
        meta = safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise RobotModelError(f"'{path}' is not UTF-8 text ({e.reason}); save it as UTF-8") from e
    except yaml.YAMLError as e:
        raise RobotModelError(f"'{path}' is not valid YAML: {e}") from e
    if not isinstance(meta, dict):
        raise RobotModelError(f"'{path}' must be a mapping of the keys {sorted(_METADATA_KEYS)}")
    unknown = set(meta) - _METADATA_KEYS
    if unknown:
        raise RobotModelError(
            f"'{path}': unknown key(s) {sorted(unknown)}; allowed: {sorted(_METADATA_KEYS)}"
        )
    if "model" not in meta:
        raise RobotModelError(f"'{path}': required key 'model' is missing")
    if "ee_site" not in meta and "ee" not in meta:
        raise RobotModelError(f"'{path}': required key 'ee' (a site or body) is missing")
    _check_metadata_types(meta, path)
    bounds = meta.get("gain_bounds") or {}
    unknown = set(bounds) - _GAIN_BOUND_KEYS
    if unknown:
        raise RobotModelError(
            f"'{path}': unknown gain_bounds key(s) {sorted(unknown)}; "
            f"allowed: {sorted(_GAIN_BOUND_KEYS)}"
        )
    for key, lohi in bounds.items():
        ok = isinstance(lohi, list | tuple) and len(lohi) == 2 and all(_is_real(x) for x in lohi)
        if not ok or not (0 <= lohi[0] < lohi[1] < math.inf):
            raise RobotModelError(
                f"'{path}': gain_bounds.{key} must be [low, high] with 0 <= low < high, "
                f"finite numbers, got {lohi!r}"
            )
    return meta


def _is_real(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


_STRING_KEYS = ("name", "description", "model", "ee_site", "ee")
_LIST_KEYS = ("q0_rad", "torque_limits_Nm", "velocity_limits_rad_s")


def _check_metadata_types(meta: Mapping[str, Any], path: Path) -> None:
    """The type of every robot.yaml key (values are checked where they are used)."""
    for key in _STRING_KEYS:
        if key in meta and not (isinstance(meta[key], str) and meta[key]):
            raise RobotModelError(
                f"'{path}': '{key}' must be a non-empty string, got {meta[key]!r}"
            )
    for key in _LIST_KEYS:
        v = meta.get(key)
        if v is not None and not (isinstance(v, list) and all(_is_real(x) for x in v)):
            raise RobotModelError(
                f"'{path}': '{key}' must be a list of finite numbers (one per joint), got {v!r}"
            )
    if "contacts" in meta and not isinstance(meta["contacts"], bool):
        raise RobotModelError(
            f"'{path}': 'contacts' must be true or false, got {meta['contacts']!r}"
        )
    if meta.get("gain_bounds") is not None and not isinstance(meta["gain_bounds"], dict):
        raise RobotModelError(
            f"'{path}': 'gain_bounds' must be a mapping, got {meta['gain_bounds']!r}"
        )
    off = meta.get("ee_offset_m")
    if off is not None and not (
        isinstance(off, list) and len(off) == 3 and all(map(_is_real, off))
    ):
        raise RobotModelError(f"'{path}': 'ee_offset_m' must be [x, y, z] in metres, got {off!r}")
    joints = meta.get("joints")
    if joints is not None and not (
        isinstance(joints, list) and all(isinstance(j, str) for j in joints)
    ):
        raise RobotModelError(f"'{path}': 'joints' must be a list of joint names, got {joints!r}")
    src = meta.get("sources")
    if src is not None and not (isinstance(src, list) and all(isinstance(x, str) for x in src)):
        raise RobotModelError(f"'{path}': 'sources' must be a list of strings, got {src!r}")


def _vector(meta: Mapping[str, Any], key: str, n: int, where: Path) -> np.ndarray | None:
    if key not in meta or meta[key] is None:
        return None
    v = np.asarray(meta[key], dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise RobotModelError(
            f"'{where}': field '{key}' must be a list of {n} finite numbers (one per joint), "
            f"got shape {v.shape}"
        )
    return v


def _check_ros_names(meta: Mapping[str, Any], n: int, where: Any) -> None:
    """``ros_joint_names``: n distinct non-empty strings; ``ros_ee_frame``: a non-empty string."""
    names = meta.get("ros_joint_names")
    if names is not None:
        ok = isinstance(names, list | tuple) and all(isinstance(x, str) and x for x in names)
        if not ok or len(names) != n or len(set(names)) != n:
            raise RobotModelError(
                f"'{where}': ros_joint_names must list {n} distinct joint names (one per arm "
                f"joint, in the order of `nsi-jax robot inspect`), got {names!r}"
            )
    frame = meta.get("ros_ee_frame")
    if frame is not None and not (isinstance(frame, str) and frame):
        raise RobotModelError(f"'{where}': ros_ee_frame must be a frame name, got {frame!r}")


def _subtree_matrix(mj: mujoco.MjModel) -> np.ndarray:
    s = np.eye(mj.nbody)
    for c in range(mj.nbody - 1, 0, -1):  # children have larger ids than parents
        s[mj.body_parentid[c]] += s[c]
    return (s > 0).astype(np.float64)


def load_robot(
    name_or_path: str | Path,
    ee_site: str | None = None,
    dtype: Any = jnp.float32,
    joint_limits: bool = False,
    *,
    ee: str | None = None,
    ee_offset_m: Sequence[float] | None = None,
    joints: Sequence[str] | None = None,
    contacts: bool | None = None,
    meshes: str = "load",
    torque_limits_Nm: Sequence[float] | None = None,
) -> Robot:
    """Load a built-in robot by name (``"panda"``, ``"iiwa14"``) or a model by path.

    Any MJCF arm loads (see :mod:`nsi_jax.plant.robot_plant`): the plant (``Robot.mj_model``) is the
    chain from the base to the end-effector, driven only by the impedance law; the model's own
    actuators are deleted, joints off the chain (fingers) are welded at their keyframe
    ``home`` (or ``qpos0``) position, contacts are off. ``Robot.report`` says what was done.

    Args:
      name_or_path: built-in name, a ``robot.yaml``, a folder holding one, or an MJCF ``.xml``.
      ee_site: end-effector site (kept for compatibility; same as ``ee``).
      dtype: floating dtype of the JAX model (float64 needs ``jax_enable_x64``).
      joint_limits: keep MuJoCo's joint-limit constraints in the simulation. Off by default:
        with them MJX runs its constraint solver every step (about 5x slower at batch 1024)
        and reverse-mode gradients through the solver's while loop fail. The ranges stay in
        ``Robot.q_limits`` either way; an impedance controller near a joint limit is a
        failure on the real robot too (Franka stops with a reflex).
      ee: end-effector frame: a site, or a body (then ``ee_offset_m`` places the frame);
        defaults to the metadata's ``ee`` / ``ee_site`` (required for a bare ``.xml``).
      ee_offset_m: (3,) [m] offset of the end-effector frame in the site's or body's frame.
      joints: the arm's joints (default: every joint on the chain to ``ee``); others are held.
      contacts: keep the model's contacts (default False: every geom's contype/conaffinity 0).
      meshes: "load" (missing mesh files are an error) or "drop" (delete mesh geoms).
      torque_limits_Nm: (n,) [Nm or N]; overrides the metadata and the model.

    Raises:
      RobotModelError: unknown name, unparsable MJCF (with MuJoCo's message), no end-effector
        frame, a floating base, fewer than 6 arm joints, a joint list off the chain, no torque
        limit anywhere, a constraint coupling the arm to a held part, malformed metadata.
      RobotFileNotFoundError: the file (or a mesh file) does not exist.
    """
    xml, meta = _resolve(name_or_path)
    where = xml if not meta else Path(xml.parent / "robot.yaml")
    plant = _plant_of(xml, meta, ee or ee_site, ee_offset_m, joints, contacts, meshes)
    mj = plant.model
    if not joint_limits:
        mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    site_id = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, plant.ee_site)
    n = mj.nv
    joint_names = plant.arm_joints
    q0, q0_source = _initial_posture(meta, plant, n, where)
    tau, tau_src = _torque_limits(meta, torque_limits_Nm, plant, where)
    vel, vel_src = _velocity_limits(meta, n, where)
    qlim = np.where(mj.jnt_limited[:, None].astype(bool), mj.jnt_range, np.array([-np.inf, np.inf]))
    bounds = {k: tuple(float(x) for x in v) for k, v in (meta.get("gain_bounds") or {}).items()}
    _check_ros_names(meta, n, where)
    report = _load_report(plant, site_id, (q0, q0_source), (tau, tau_src), (vel, vel_src))
    return Robot(
        name=str(meta.get("name", xml.stem)),
        ee_site=plant.ee_site,
        ee_site_id=int(site_id),
        ee_body_id=int(mj.site_bodyid[site_id]),
        n=int(n),
        joint_names=joint_names,
        q0=np.asarray(q0, dtype=np.float64),
        torque_limits=np.asarray(tau, dtype=np.float64),
        velocity_limits=vel,
        q_limits=np.asarray(qlim, dtype=np.float64),
        gain_bounds=bounds,
        path=xml,
        metadata=dict(meta),
        **_model_fields(mj, jnp.dtype(dtype)),
        report=report,
    )


def _model_fields(mj: mujoco.MjModel, dtype) -> dict[str, Any]:
    """The Robot fields derived from the plant ``mj``: the MJX model in ``dtype``, its data
    template, the body subtree matrix, per-dof joint kinds and bodies."""
    mjx_model = _put_model(mj, dtype)
    return dict(
        mj_model=mj,
        mjx_model=mjx_model,
        subtree_matrix=_subtree_matrix(mj),
        dof_is_hinge=np.asarray(mj.jnt_type[mj.dof_jntid] == mujoco.mjtJoint.mjJNT_HINGE),
        dof_body=np.asarray(mj.dof_bodyid, dtype=np.int64),
        data_template=_make_data(mjx_model),
    )


def _load_report(plant: Plant, site_id: int, q0, torque, velocity) -> LoadReport:
    """What loading did: the plant's report parts, and (value, source) of q0, the torque
    limits [Nm | N] and the velocity limits; the manipulability at q0."""
    (q, q0_source), (tau, tau_src), (vel, vel_src) = q0, torque, velocity
    return LoadReport(
        **plant.report_parts,
        q0_source=q0_source,
        torque_limits_Nm=tuple(float(x) for x in tau),
        torque_limit_sources=tau_src,
        velocity_limits_rad_s=tuple(float(x) for x in vel),
        velocity_limit_sources=vel_src,
        manipulability_q0=manipulability(plant.model, site_id, q),
    )


def _plant_of(
    xml: Path,
    meta: Mapping[str, Any],
    ee: str | None,
    ee_offset_m: Sequence[float] | None,
    joints: Sequence[str] | None,
    contacts: bool | None,
    meshes: str,
) -> Plant:
    """The arm-only plant of ``xml``; each option not given comes from the metadata."""
    frame = ee or meta.get("ee") or meta.get("ee_site")
    if ee_offset_m is None:
        ee_offset_m = meta.get("ee_offset_m")
    if joints is None:
        joints = meta.get("joints")
    if contacts is None:
        contacts = bool(meta.get("contacts", False))
    return build_plant(xml, frame, ee_offset_m, joints, contacts, meshes)


def _initial_posture(
    meta: Mapping[str, Any], plant: Plant, n: int, where: Path
) -> tuple[np.ndarray, str]:
    """(q0 (n,) [rad | m], its source): robot.yaml's ``q0_rad``, else the plant's held values
    of the arm joints (keyframe "home" or qpos0)."""
    q0 = _vector(meta, "q0_rad", n, where)
    if q0 is None:
        return plant.held_qpos[plant.arm_qpos_original].copy(), plant.held_from
    return q0, "robot.yaml q0_rad"


def _velocity_limits(
    meta: Mapping[str, Any], n: int, where: Path
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(n,) joint velocity limits [rad/s | m/s] and their sources: robot.yaml's, else none
    (inf: an MJCF has no velocity limits)."""
    vel = _vector(meta, "velocity_limits_rad_s", n, where)
    if vel is None:
        return np.full(n, np.inf), ("none",) * n
    return vel, ("robot.yaml",) * n


def _torque_limits(
    meta: Mapping[str, Any], given: Sequence[float] | None, plant: Plant, where: Path
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(n,) |τ| limits and their sources: argument, robot.yaml, the model's actuators/joints."""
    n = len(plant.arm_joints)
    if given is not None:
        tau = _vector({"torque_limits_Nm": given}, "torque_limits_Nm", n, Path("torque_limits_Nm"))
        src = ("torque_limits_Nm argument",) * n
    else:
        tau = _vector(meta, "torque_limits_Nm", n, where)
        src = ("robot.yaml torque_limits_Nm",) * n
    if tau is None:
        missing = [
            name
            for name, lim in zip(plant.arm_joints, plant.actuator_limits, strict=True)
            if lim is None
        ]
        if missing:
            raise RobotModelError(
                f"no torque limit for joint(s) {missing} of '{plant.report_parts['source']}': no "
                "actuator forcerange, motor ctrlrange or joint actuatorfrcrange; give "
                "torque_limits_Nm (one per arm joint) in a robot.yaml (nsi-jax robot init "
                "--torque-limits ...) or to load_robot(..., torque_limits_Nm=[...])"
            )
        tau = np.array([lim[0] for lim in plant.actuator_limits])
        src = tuple(lim[1] for lim in plant.actuator_limits)
    if np.any(tau <= 0):
        raise RobotModelError(f"'{where}': torque limits must be positive, got {tau.tolist()}")
    return tau, src
