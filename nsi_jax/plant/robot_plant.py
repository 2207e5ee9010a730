"""The simulated plant of an arm read from any MJCF file: ``build_plant(xml, ...) -> Plant``.

Public MJCF models are written for position-controlled simulation: they carry their own servos
(``position`` / ``general`` actuators), grippers with finger joints, tendons and equality
constraints coupling the fingers, mesh collision geoms and no end-effector site. nsi_jax's plant
is the arm alone, driven only by the impedance law's ``qfrc_applied``. Built with
:class:`mujoco.MjSpec` from the original file:

* **arm joints**: the joints on the chain from the world to the end-effector body (or the
  ``joints`` given, which must lie on that chain); every other joint is *held*: its body is
  welded to its parent at the held position (keyframe ``home``, else ``qpos0``), so its mass
  stays in M(q) and g(q);
* **actuators**: all deleted (recorded first: torque limits come from their ``forcerange``, or a
  motor's ``ctrlrange x gear``, never from a position servo's ``ctrlrange`` in radians);
* **tendons, equality constraints, sensors, keyframes**: those that only concern held joints
  (or are constant once they are welded) are deleted; one that couples an arm joint to a held
  part is an error;
* **contacts**: off by default (``contype = conaffinity = 0`` on every geom, explicit pairs
  deleted), so MJX never runs (mesh) collision for an arm in free space;
* **end-effector**: a site, or a body with an offset (a site ``nsi_jax_ee`` is added).

What was done is recorded in a :class:`LoadReport` (``nsi-jax robot inspect`` prints it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from ..errors import RobotFileNotFoundError, RobotModelError

TASK_DIM = 6
EE_SITE = "nsi_jax_ee"
"""Name of the site added to the end-effector body when the end-effector is a body (or a site
with an offset)."""

_JNT = mujoco.mjtJoint
_OBJ = mujoco.mjtObj
_TYPE_NAMES = {
    int(_JNT.mjJNT_FREE): "free",
    int(_JNT.mjJNT_BALL): "ball",
    int(_JNT.mjJNT_SLIDE): "slide",
    int(_JNT.mjJNT_HINGE): "hinge",
}


@dataclasses.dataclass(frozen=True)
class ActuatorInfo:
    """One actuator of the original model, deleted from the plant.

    kind: "motor" | "position" | "velocity" | "general"; target: "joint 'j1'", "tendon 'split'"...
    gear: first gear entry; forcerange: (lo, hi) [N or Nm] or None if not force-limited;
    ctrlrange: (lo, hi) in the actuator's control units or None.
    """

    name: str
    kind: str
    target: str
    gear: float
    forcerange: tuple[float, float] | None
    ctrlrange: tuple[float, float] | None


@dataclasses.dataclass(frozen=True)
class LoadReport:
    """What ``load_robot`` understood of a model and what it changed to build the plant.

    Attributes:
      source: the MJCF file.
      arm_joints: controlled joints, qpos order; joint_types: "hinge" | "slide" of each.
      joints_given: True when the arm joints were given (``joints=``), not found.
      held_joints: ``(name, values)`` of each welded joint (values: its qpos entries, rad or m).
      held_from: where the held values come from ("keyframe 'home'" | "qpos0").
      q0_source: where ``Robot.q0`` comes from.
      torque_limits_Nm / torque_limit_sources: per arm joint, and where each came from.
      velocity_limits_rad_s / velocity_limit_sources: the same for velocity limits.
      actuators: the actuators neutralized (deleted from the plant).
      removed: other elements deleted, one line each ("tendon 'split' (held joints only)").
      contact_geoms_disabled: geoms whose contype/conaffinity were set to 0.
      contact_pairs_removed: explicit ``<contact><pair>`` deleted.
      contacts_kept: True when loaded with ``contacts=True``.
      mesh_geoms_dropped: geoms removed by ``meshes="drop"``.
      ee: ``(kind, name)`` the user's end-effector, kind "site" | "body"; ee_offset_m: (3,).
      ee_site: the plant's end-effector site; ee_body: its body.
      total_mass_kg: all bodies of the plant; moving_mass_kg: bodies that move with the arm.
      manipulability_q0: ``sqrt(det(J J^T))`` of the end-effector Jacobian at q0.
      warnings: things that load but deserve a look.
    """

    source: str
    arm_joints: tuple[str, ...]
    joint_types: tuple[str, ...]
    joints_given: bool
    held_joints: tuple[tuple[str, tuple[float, ...]], ...]
    held_from: str
    q0_source: str
    torque_limits_Nm: tuple[float, ...]
    torque_limit_sources: tuple[str, ...]
    velocity_limits_rad_s: tuple[float, ...]
    velocity_limit_sources: tuple[str, ...]
    actuators: tuple[ActuatorInfo, ...]
    removed: tuple[str, ...]
    contact_geoms_disabled: int
    contact_pairs_removed: int
    contacts_kept: bool
    mesh_geoms_dropped: int
    ee: tuple[str, str]
    ee_offset_m: tuple[float, float, float]
    ee_site: str
    ee_body: str
    total_mass_kg: float
    moving_mass_kg: float
    manipulability_q0: float
    warnings: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Plant:
    """Result of :func:`build_plant`: the compiled plant, the compiled original and the report
    (without the limit and q0 fields, which :func:`nsi_jax.plant.robot.load_robot` fills)."""

    model: mujoco.MjModel
    original: mujoco.MjModel
    ee_site: str
    arm_joints: tuple[str, ...]
    arm_qpos_original: np.ndarray  # (n,) qpos addresses of the arm joints in the original
    held_qpos: np.ndarray  # (nq_original,) qpos of the original with the held values
    held_from: str
    actuator_limits: tuple[tuple[float, str] | None, ...]  # per arm joint (value, source)
    report_parts: dict


def _name(m: mujoco.MjModel, obj: int, i: int) -> str:
    return mujoco.mj_id2name(m, obj, i) or f"#{i}"


def _eq_label(m: mujoco.MjModel, e: int) -> str:
    """ "'name'" or, unnamed, "joint #0" (type and id)."""
    name = mujoco.mj_id2name(m, _OBJ.mjOBJ_EQUALITY, e)
    if name:
        return repr(name)
    return f"{mujoco.mjtEq(int(m.eq_type[e])).name[5:].lower()} #{e}"


def _joint_label(m: mujoco.MjModel, j: int) -> str:
    return mujoco.mj_id2name(m, _OBJ.mjOBJ_JOINT, j) or f"joint{j}"


def _check_mesh_files(spec: mujoco.MjSpec, xml: Path) -> list[tuple[object, Path]]:
    """(mesh, path) of every mesh whose file does not exist."""
    meshdir = Path(spec.meshdir or "")
    base = meshdir if meshdir.is_absolute() else xml.parent / meshdir
    missing = []
    for mesh in spec.meshes:
        if not mesh.file:
            continue
        f = Path(mesh.file)
        if spec.strippath:
            f = Path(f.name)
        p = f if f.is_absolute() else base / f
        if not p.is_file():
            missing.append((mesh, p))
    return missing


def _drop_meshes(spec: mujoco.MjSpec) -> tuple[int, list[str]]:
    """Delete every geom of type mesh and every mesh asset; return (count, warnings)."""
    warnings = []
    lost: dict[str, int] = {}
    count = 0
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            count += 1
            body = g.parent
            if not body.explicitinertial and body.name != "world":
                lost[body.name] = lost.get(body.name, 0) + 1
            spec.delete(g)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for body, k in lost.items():
        warnings.append(
            f"body {body!r} has no <inertial> and lost {k} mesh geom(s): its mass and inertia "
            "now come from its other geoms only; give it an <inertial> element"
        )
    return count, warnings


def _actuator_kind(m: mujoco.MjModel, a: int) -> str:
    gt, bt = int(m.actuator_gaintype[a]), int(m.actuator_biastype[a])
    g, b = m.actuator_gainprm[a], m.actuator_biasprm[a]
    fixed = gt == int(mujoco.mjtGain.mjGAIN_FIXED)
    if fixed and bt == int(mujoco.mjtBias.mjBIAS_NONE):
        return "motor"
    if fixed and bt == int(mujoco.mjtBias.mjBIAS_AFFINE) and b[0] == 0:
        if g[0] > 0 and np.isclose(b[1], -g[0]) and b[2] <= 0:
            return "position"
        if g[0] > 0 and b[1] == 0 and np.isclose(b[2], -g[0]):
            return "velocity"
    return "general"


def _actuator_target(m: mujoco.MjModel, a: int) -> tuple[str, int]:
    """("joint 'j1'", joint id) or ("tendon 'x'", -1)..."""
    trn, i = int(m.actuator_trntype[a]), int(m.actuator_trnid[a, 0])
    T = mujoco.mjtTrn
    if trn in (int(T.mjTRN_JOINT), int(T.mjTRN_JOINTINPARENT)):
        return f"joint {_joint_label(m, i)!r}", i
    if trn == int(T.mjTRN_TENDON):
        return f"tendon {_name(m, _OBJ.mjOBJ_TENDON, i)!r}", -1
    if trn in (int(T.mjTRN_SITE), int(T.mjTRN_SLIDERCRANK)):
        return f"site {_name(m, _OBJ.mjOBJ_SITE, i)!r}", -1
    if trn == int(T.mjTRN_BODY):
        return f"body {_name(m, _OBJ.mjOBJ_BODY, i)!r}", -1
    return "unknown", -1


def _actuators(m: mujoco.MjModel) -> tuple[list[ActuatorInfo], list[int]]:
    infos, joints = [], []
    for a in range(m.nu):
        target, j = _actuator_target(m, a)
        fr = (
            tuple(float(x) for x in m.actuator_forcerange[a])
            if m.actuator_forcelimited[a]
            else None
        )
        cr = tuple(float(x) for x in m.actuator_ctrlrange[a]) if m.actuator_ctrllimited[a] else None
        infos.append(
            ActuatorInfo(
                name=_name(m, _OBJ.mjOBJ_ACTUATOR, a),
                kind=_actuator_kind(m, a),
                target=target,
                gear=float(m.actuator_gear[a, 0]),
                forcerange=fr,
                ctrlrange=cr,
            )
        )
        joints.append(j)
    return infos, joints


def actuator_torque_limit(m: mujoco.MjModel, j: int, infos, joints) -> tuple[float, str] | None:
    """|τ| limit of joint ``j`` from its actuators: forcerange x gear, else a motor's
    ctrlrange x gear x gain, else the joint's actuatorfrcrange. Never a servo's ctrlrange."""
    found = []
    for a, (info, aj) in enumerate(zip(infos, joints, strict=True)):
        if aj != j:
            continue
        gear = abs(info.gear)
        if info.forcerange is not None:
            found.append(
                (max(abs(x) for x in info.forcerange) * gear, f"actuator {info.name!r} forcerange")
            )
        elif info.kind == "motor" and info.ctrlrange is not None:
            gain = abs(float(m.actuator_gainprm[a, 0]))
            found.append(
                (
                    max(abs(x) for x in info.ctrlrange) * gear * gain,
                    f"motor {info.name!r} ctrlrange x gear",
                )
            )
    if found:
        return max(found)
    if m.jnt_actfrclimited[j]:
        lim = float(np.max(np.abs(m.jnt_actfrcrange[j])))
        return lim, f"joint {_joint_label(m, j)!r} actuatorfrcrange"
    return None


def _resolve_ee(m: mujoco.MjModel, ee: str | None, xml: Path) -> tuple[str, int, int]:
    """(kind, id, body id) of the end-effector frame named ``ee`` (a site first, then a body)."""
    sites = [_name(m, _OBJ.mjOBJ_SITE, i) for i in range(m.nsite)]
    bodies = [_name(m, _OBJ.mjOBJ_BODY, b) for b in range(1, m.nbody)]
    if ee is None:
        raise RobotModelError(
            f"no end-effector frame given for '{xml}'; pass ee_site=SITE or ee=SITE_OR_BODY "
            f"(CLI: --ee); sites: {sites}, bodies: {bodies}"
        )
    s = mujoco.mj_name2id(m, _OBJ.mjOBJ_SITE, ee)
    if s >= 0:
        return "site", s, int(m.site_bodyid[s])
    b = mujoco.mj_name2id(m, _OBJ.mjOBJ_BODY, ee)
    if b > 0:
        return "body", b, b
    raise RobotModelError(
        f"site {ee!r} not in model '{xml}' (no body of that name either); pass ee= one of the "
        f"sites {sites} or a body of {bodies} (with ee_offset_m=[x, y, z])"
    )


def _chain_bodies(m: mujoco.MjModel, body: int) -> list[int]:
    chain = []
    while body > 0:
        chain.append(body)
        body = int(m.body_parentid[body])
    return chain[::-1]


def _arm_joints(
    m: mujoco.MjModel, ee_body: int, joints: Sequence[str] | None, xml: Path, ee_label: str
) -> list[int]:
    chain = _chain_bodies(m, ee_body)
    on_chain = [
        j for b in chain for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
    ]
    for j in on_chain:
        t = int(m.jnt_type[j])
        if t in (int(_JNT.mjJNT_FREE), int(_JNT.mjJNT_BALL)) and (
            joints is None or _joint_label(m, j) in joints
        ):
            raise RobotModelError(
                f"joint {_joint_label(m, j)!r} in '{xml}' is a {_TYPE_NAMES[t]} joint on the chain "
                f"to the end-effector {ee_label} (a floating base); nsi_jax supports fixed-base "
                "arms of hinge and slide joints only (weld the base to the world: remove that "
                "joint)"
            )
    if joints is None:
        return on_chain
    names = [_joint_label(m, j) for j in on_chain]
    seen, arm = set(), []
    for name in joints:
        if name in seen:
            raise RobotModelError(f"joints: {name!r} is listed twice; list each arm joint once")
        seen.add(name)
        j = mujoco.mj_name2id(m, _OBJ.mjOBJ_JOINT, name)
        if j < 0:
            raise RobotModelError(f"joints: no joint {name!r} in '{xml}'; chain joints: {names}")
        if j not in on_chain:
            raise RobotModelError(
                f"joints: {name!r} is not on the chain from the base to the end-effector "
                f"{ee_label}, so the list is not a chain; list joints of {names} only (or pick "
                "another ee)"
            )
        arm.append(j)
    return sorted(arm)


def _rigid_root(m: mujoco.MjModel, arm_bodies: set[int], body: int) -> int:
    """Nearest body at or above ``body`` that carries an arm joint (0: fixed to the world)."""
    while body > 0 and body not in arm_bodies:
        body = int(m.body_parentid[body])
    return body


def _local_pose(d: mujoco.MjData, parent: int, child: int) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``child`` in ``parent``'s frame from the world poses in ``d``."""
    q_inv = np.zeros(4)
    mujoco.mju_negQuat(q_inv, d.xquat[parent])
    pos = np.zeros(3)
    mujoco.mju_rotVecQuat(pos, d.xpos[child] - d.xpos[parent], q_inv)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, q_inv, d.xquat[child])
    return pos, quat / np.linalg.norm(quat)


def _tendon_joints(m: mujoco.MjModel, t: int) -> tuple[set[int], set[int]]:
    """(joints, bodies) a tendon wraps (bodies of its sites and geoms)."""
    joints, bodies = set(), set()
    W = mujoco.mjtWrap
    for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
        kind, obj = int(m.wrap_type[w]), int(m.wrap_objid[w])
        if kind == int(W.mjWRAP_JOINT):
            joints.add(obj)
        elif kind in (int(W.mjWRAP_SITE),):
            bodies.add(int(m.site_bodyid[obj]))
        elif kind in (int(W.mjWRAP_SPHERE), int(W.mjWRAP_CYLINDER)):
            bodies.add(int(m.geom_bodyid[obj]))
    return joints, bodies


def _eq_bodies(m: mujoco.MjModel, e: int) -> list[int]:
    ids = [int(m.eq_obj1id[e]), int(m.eq_obj2id[e])]
    if int(m.eq_objtype[e]) == int(_OBJ.mjOBJ_SITE):
        return [int(m.site_bodyid[i]) for i in ids]
    return ids


def _read_spec(xml: Path, meshes: str) -> tuple[mujoco.MjSpec, mujoco.MjModel, int, list[str]]:
    """(spec, compiled original, mesh geoms dropped, warnings); missing mesh files are an error
    unless ``meshes == "drop"``."""
    if meshes not in ("load", "drop"):
        raise RobotModelError(f"meshes: 'load' or 'drop', got {meshes!r}")
    try:
        spec = mujoco.MjSpec.from_file(str(xml))
    except ValueError as e:
        raise RobotModelError(f"MuJoCo could not load MJCF '{xml}': {e}") from e
    dropped, warnings = 0, []
    if meshes == "drop":
        dropped, warnings = _drop_meshes(spec)
    else:
        missing = _check_mesh_files(spec, xml)
        if missing:
            mesh, p = missing[0]
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise RobotFileNotFoundError(
                f"mesh {mesh.name or p.stem!r} of '{xml}': file '{p}' not found{more}; put the "
                "mesh files "
                "there, or load without them: load_robot(..., meshes='drop') / --drop-meshes "
                "(drops the geoms that use meshes)"
            )
    try:
        orig = spec.compile()
    except ValueError as e:
        hint = ""
        if "Error opening file" in str(e):
            hint = " (a file the model names is missing: check its paths, meshdir and texturedir)"
        raise RobotModelError(f"MuJoCo could not load MJCF '{xml}': {e}{hint}") from e
    return spec, orig, dropped, warnings


def _check_arm(m: mujoco.MjModel, arm: list[int], xml: Path, ee_label: str) -> None:
    """Arm joints are hinge/slide, at least 6, and no body mixes arm and held joints."""
    for j in arm:
        t = int(m.jnt_type[j])
        if t not in (int(_JNT.mjJNT_HINGE), int(_JNT.mjJNT_SLIDE)):
            raise RobotModelError(
                f"joints: {_joint_label(m, j)!r} is a {_TYPE_NAMES[t]} joint; arm joints must be "
                "hinge or slide joints"
            )
    if len(arm) < TASK_DIM:
        raise RobotModelError(
            f"model '{xml}' has {len(arm)} joints on the chain to the end-effector {ee_label}; "
            f"Cartesian impedance in 6-D needs at least 6 (redundancy r = n - 6 >= 0): pick an "
            "ee further out, or pass all arm joints in joints=[...]"
        )
    arm_bodies = {int(m.jnt_bodyid[j]) for j in arm}
    for j in range(m.njnt):
        b = int(m.jnt_bodyid[j])
        if j not in arm and b in arm_bodies:
            others = [_joint_label(m, i) for i in arm if int(m.jnt_bodyid[i]) == b]
            raise RobotModelError(
                f"joints: body {_name(m, _OBJ.mjOBJ_BODY, b)!r} has arm joint(s) {others} and "
                f"held joint {_joint_label(m, j)!r}; list all of a body's joints or none"
            )


def _ee_offset(ee_offset_m: Sequence[float] | None) -> np.ndarray:
    offset = np.zeros(3) if ee_offset_m is None else np.asarray(ee_offset_m, np.float64)
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise RobotModelError(f"ee_offset_m: 3 finite numbers [m], got {list(np.ravel(offset))}")
    return offset


def _tendon_plan(m: mujoco.MjModel, arm: set[int], root) -> tuple[set[int], dict, list[str]]:
    """(tendons to delete, {tendon: touches the arm}, report lines). A tendon with a passive
    force that couples arm and held joints is an error."""
    delete, touches, removed = set(), {}, []
    for t in range(m.ntendon):
        tj, tb = _tendon_joints(m, t)
        held = tj - arm
        touches[t] = bool(tj & arm) or len({root(b) for b in tb}) > 1
        passive = bool(m.tendon_stiffness[t] or m.tendon_damping[t] or m.tendon_frictionloss[t])
        tname = _name(m, _OBJ.mjOBJ_TENDON, t)
        if held and passive and touches[t]:
            raise RobotModelError(
                f"tendon {tname!r} couples arm joints to held joints "
                f"{sorted(_joint_label(m, j) for j in held)} with stiffness/damping/friction; "
                "remove it from the model, or put those joints in joints=[...]"
            )
        if not touches[t] or not passive or held:
            delete.add(t)
            why = "held parts only" if not touches[t] else "no passive force, actuation only"
            removed.append(f"tendon {tname!r} ({why})")
    return delete, touches, removed


def _equality_plan(
    m: mujoco.MjModel, arm: set[int], touches: dict, root, xml: Path
) -> tuple[set[int], list[str], list[str]]:
    """(equalities to delete, report lines, warnings). One that couples the arm to a held part
    (or to the world) is an error."""
    E = mujoco.mjtEq
    delete, removed, warnings = set(), [], []
    for e in range(m.neq):
        label, et = _eq_label(m, e), int(m.eq_type[e])
        objs = {int(m.eq_obj1id[e])} | ({int(m.eq_obj2id[e])} if m.eq_obj2id[e] >= 0 else set())
        why = None
        if not m.eq_active0[e]:
            why = "inactive"
        elif et == int(E.mjEQ_JOINT) and not objs & arm:
            why = "held joints only"
        elif et == int(E.mjEQ_JOINT) and objs <= arm:
            warnings.append(
                f"equality {label} couples arm joints: kept, MJX runs its constraint solver "
                "every step (slower, no reverse-mode gradients)"
            )
            continue
        elif et == int(E.mjEQ_TENDON) and not any(touches[t] for t in objs):
            why = "tendons of held parts only"
        elif et in (int(E.mjEQ_CONNECT), int(E.mjEQ_WELD)):
            if len({root(b) for b in _eq_bodies(m, e)}) == 1:
                why = "bodies rigidly attached once welded"
        if why is None:
            raise RobotModelError(
                f"equality constraint {label} in '{xml}' couples the arm to another part; "
                "remove it from the model (or make it inactive), or change joints=[...]"
            )
        delete.add(e)
        removed.append(f"equality {label} ({why})")
    return delete, removed, warnings


def _weld(spec: mujoco.MjSpec, m: mujoco.MjModel, d: mujoco.MjData, held: list[int]) -> None:
    """Delete the held joints, baking each body's pose at the held values (from ``d``, the
    original's kinematics) into its pos/quat relative to its parent."""
    bodies = {int(m.jnt_bodyid[j]) for j in held}
    poses = {b: _local_pose(d, int(m.body_parentid[b]), b) for b in bodies}
    for b in spec.bodies:
        if b.id in poses:
            if b.frame is not None:
                raise RobotModelError(
                    f"body {b.name!r} sits in a <frame> and has held joints; move it out of the "
                    "frame or make its joints arm joints"
                )
            b.pos, b.quat = poses[b.id]
            b.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    held_ids = set(held)
    for jn in [j for j in spec.joints if j.id in held_ids]:
        spec.delete(jn)


def _strip(spec: mujoco.MjSpec, eqs: set[int], tendons: set[int], contacts: bool) -> int:
    """Delete actuators, sensors, keyframes and the planned equalities and tendons; without
    ``contacts`` zero every geom's contype/conaffinity and delete explicit pairs (returned)."""
    for group in (spec.actuators, spec.sensors, spec.keys):
        for x in list(group):
            spec.delete(x)
    for e in [e for e in spec.equalities if e.id in eqs]:
        spec.delete(e)
    for t in [t for t in spec.tendons if t.id in tendons]:
        spec.delete(t)
    pairs = 0
    if not contacts:
        for g in spec.geoms:
            g.contype, g.conaffinity = 0, 0
        for p in list(spec.pairs):
            spec.delete(p)
            pairs += 1
    return pairs


def _add_ee_site(
    spec: mujoco.MjSpec, m: mujoco.MjModel, kind: str, ee: str, ee_id: int, offset: np.ndarray
) -> str:
    """Name of the plant's end-effector site: ``ee`` itself (a site, no offset), else a site
    :data:`EE_SITE` added at the offset in the site's or body's frame."""
    if kind == "site" and not np.any(offset):
        return ee
    if kind == "site":
        pos0, quat0, body_id = (
            m.site_pos[ee_id].copy(),
            m.site_quat[ee_id].copy(),
            m.site_bodyid[ee_id],
        )
    else:
        pos0, quat0, body_id = np.zeros(3), np.array([1.0, 0, 0, 0]), ee_id
    shift = np.zeros(3)
    mujoco.mju_rotVecQuat(shift, offset, quat0)
    body = next(b for b in spec.bodies if b.id == body_id)
    body.add_site(name=EE_SITE, pos=pos0 + shift, quat=quat0, size=[0.01, 0, 0])
    return EE_SITE


def _plant_warnings(plant: mujoco.MjModel) -> list[str]:
    warnings = [
        f"joint {_joint_label(plant, int(plant.dof_jntid[i]))!r} has frictionloss: MJX runs its "
        "constraint solver every step (slower, no reverse-mode gradients)"
        for i in range(plant.nv)
        if plant.dof_frictionloss[i] > 0
    ]
    if np.any(plant.body_gravcomp != 0):
        warnings.append("bodies with gravcomp: nsi_jax's gravity model g(q) ignores gravcomp")
    return warnings


def build_plant(
    xml: Path,
    ee: str | None,
    ee_offset_m: Sequence[float] | None = None,
    joints: Sequence[str] | None = None,
    contacts: bool = False,
    meshes: str = "load",
) -> Plant:
    """Read ``xml`` and build the arm-only plant (see the module docstring).

    Args:
      xml: MJCF file. ee: end-effector site or body name. ee_offset_m: (3,) offset [m] in the
        site's (or body's) frame. joints: arm joint names (default: the chain to ``ee``).
      contacts: keep the model's contacts. meshes: "load" | "drop" (delete mesh geoms).

    Raises:
      RobotModelError: each unusable structure, with the fix in the message.
    """
    offset = _ee_offset(ee_offset_m)
    spec, m, dropped, warnings = _read_spec(xml, meshes)
    kind, ee_id, ee_body = _resolve_ee(m, ee, xml)
    ee_label = f"{kind} {ee!r}"
    arm = _arm_joints(m, ee_body, joints, xml, ee_label)
    _check_arm(m, arm, xml, ee_label)
    held = [j for j in range(m.njnt) if j not in set(arm)]
    qpos, held_from, d = _held_values(m)
    # record what goes (ids refer to `m`, compiled from `spec`), then edit the spec
    infos, act_joints = _actuators(m)
    limits = tuple(actuator_torque_limit(m, j, infos, act_joints) for j in arm)
    del_tendons, del_eqs, removed, plan_warnings = _removal_plan(m, arm, held, xml)
    warnings += plan_warnings
    _weld(spec, m, d, held)
    pairs = _strip(spec, del_eqs, del_tendons, contacts)
    ee_site = _add_ee_site(spec, m, kind, str(ee), ee_id, offset)
    plant = _compile_plant(spec, xml, len(arm))
    warnings += _plant_warnings(plant)
    parts = dict(
        source=str(xml),
        arm_joints=tuple(_joint_label(m, j) for j in arm),
        joint_types=tuple(_TYPE_NAMES[int(m.jnt_type[j])] for j in arm),
        joints_given=joints is not None,
        held_joints=tuple(
            (_joint_label(m, j), tuple(float(x) for x in qpos[_qpos_slice(m, j)])) for j in held
        ),
        held_from=held_from,
        actuators=tuple(infos),
        removed=tuple(removed),
        **_contact_parts(m, contacts, pairs),
        mesh_geoms_dropped=dropped,
        ee=(kind, str(ee)),
        ee_offset_m=tuple(float(x) for x in offset),
        ee_site=ee_site,
        ee_body=_name(m, _OBJ.mjOBJ_BODY, ee_body),
        **_mass_parts(plant),
        warnings=tuple(warnings),
    )
    return Plant(
        model=plant,
        original=m,
        ee_site=ee_site,
        arm_joints=parts["arm_joints"],
        arm_qpos_original=np.array([m.jnt_qposadr[j] for j in arm], np.int64),
        held_qpos=qpos,
        held_from=held_from,
        actuator_limits=limits,
        report_parts=parts,
    )


def _held_values(m: mujoco.MjModel) -> tuple[np.ndarray, str, mujoco.MjData]:
    """(qpos, where it comes from, data at it after kinematics): the keyframe "home", else
    qpos0. The joints off the arm are welded where these values put them."""
    key = mujoco.mj_name2id(m, _OBJ.mjOBJ_KEY, "home")
    qpos = m.key_qpos[key].copy() if key >= 0 else m.qpos0.copy()
    held_from = "keyframe 'home'" if key >= 0 else "qpos0"
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return qpos, held_from, d


def _removal_plan(
    m: mujoco.MjModel, arm: Sequence[int], held: Sequence[int], xml: Path
) -> tuple[set[int], set[int], list[str], list[str]]:
    """(tendons to delete, equalities to delete, what goes as report lines, warnings): what the
    arm-only plant cannot keep of ``m`` (tendons and equalities off the arm or across held
    joints, sensors, keyframes), and the free joints that are held."""
    arm_set = set(arm)
    arm_bodies = {int(m.jnt_bodyid[j]) for j in arm}

    def root(b: int) -> int:
        return _rigid_root(m, arm_bodies, b)

    del_tendons, touches, removed = _tendon_plan(m, arm_set, root)
    del_eqs, eq_removed, warnings = _equality_plan(m, arm_set, touches, root, xml)
    removed += eq_removed
    if m.nsensor:
        removed.append(f"{m.nsensor} sensor(s)")
    if m.nkey:
        removed.append(f"{m.nkey} keyframe(s) (q0 and the held values are read from them first)")
    warnings += [
        f"free joint {_joint_label(m, j)!r} (off the arm's chain) is held: its body is fixed "
        "where the keyframe puts it"
        for j in held
        if int(m.jnt_type[j]) == int(_JNT.mjJNT_FREE)
    ]
    return del_tendons, del_eqs, removed, warnings


def _compile_plant(spec, xml: Path, n_arm: int) -> mujoco.MjModel:
    """The edited spec compiled; RobotModelError if MuJoCo refuses it or if its dofs are not
    the ``n_arm`` arm joints."""
    try:
        plant = spec.compile()
    except ValueError as e:
        raise RobotModelError(
            f"building the arm-only plant of '{xml}' failed in MuJoCo: {e}"
        ) from e
    if plant.nv != n_arm:  # a joint the analysis missed (e.g. inside an attached model)
        raise RobotModelError(
            f"'{xml}': the plant has {plant.nv} dofs but {n_arm} arm joints were found; "
            "report this model to nsi_jax"
        )
    return plant


def _contact_parts(m: mujoco.MjModel, contacts: bool, pairs: int) -> dict:
    """The report's contact fields: geoms whose contacts were disabled, pairs removed, kept."""
    collidable = int(np.sum((m.geom_contype != 0) | (m.geom_conaffinity != 0)))
    return dict(
        contact_geoms_disabled=0 if contacts else collidable,
        contact_pairs_removed=pairs,
        contacts_kept=bool(contacts),
    )


def _mass_parts(plant: mujoco.MjModel) -> dict:
    """The report's masses [kg]: every body of the plant, and those the arm's joints move."""
    plant_arm_bodies = {int(b) for b in plant.jnt_bodyid}
    moving = [b for b in range(plant.nbody) if _rigid_root(plant, plant_arm_bodies, b) > 0]
    return dict(
        total_mass_kg=float(np.sum(plant.body_mass)),
        moving_mass_kg=float(sum(plant.body_mass[b] for b in moving)),
    )


def _qpos_slice(m: mujoco.MjModel, j: int) -> slice:
    nq = {int(_JNT.mjJNT_FREE): 7, int(_JNT.mjJNT_BALL): 4}.get(int(m.jnt_type[j]), 1)
    return slice(int(m.jnt_qposadr[j]), int(m.jnt_qposadr[j]) + nq)


def manipulability(plant: mujoco.MjModel, site: int, q: np.ndarray) -> float:
    """``sqrt(det(J J^T))`` of the (6, n) site Jacobian at ``q`` (MuJoCo C, float64)."""
    d = mujoco.MjData(plant)
    d.qpos[:] = q
    mujoco.mj_kinematics(plant, d)
    mujoco.mj_comPos(plant, d)
    jp, jr = np.zeros((3, plant.nv)), np.zeros((3, plant.nv))
    mujoco.mj_jacSite(plant, d, jp, jr, site)
    J = np.vstack([jp, jr])
    return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))
