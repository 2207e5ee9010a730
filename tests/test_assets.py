"""Checks of the robot assets (assets/*/ and the test fixtures tests/assets/*/).

Uses only MuJoCo's C bindings, numpy and PyYAML (not the nsi_jax package), so that a broken
asset is reported as such and not as a package failure.

What is checked, for every robot.yaml:
  * the metadata has exactly the schema keys (and sane values);
  * its MJCF compiles; nq == nv == len(q0) == number of actuators; hinge/slide joints only;
    one gear-1 motor per joint, in joint order, whose ctrlrange equals +-torque_limits;
    keyframe "home" equals q0; site "flange" exists; every geom has contype = conaffinity = 0;
    moving bodies have positive mass; M(q0) (mj_fullM) is symmetric positive definite; the
    flange Jacobian at q0 has full rank (q0 is not singular).
For the Panda, the Panda on a rail, the iiwa 14 and the UR5e-like arm6, the flange pose that
MuJoCo computes is compared with an independent numpy implementation of the published DH
table (modified DH for the Panda, standard DH for the iiwa and the UR5e).
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
ROBOT_YAMLS = sorted(REPO.glob("assets/*/robot.yaml")) + sorted(
    REPO.glob("tests/assets/*/robot.yaml")
)
EXPECTED = {"panda", "iiwa14", "arm6", "panda_rail"}

SCHEMA_KEYS = {
    "name",
    "description",
    "model",
    "ee_site",
    "q0_rad",
    "torque_limits_Nm",
    "velocity_limits_rad_s",
    "gain_bounds",
    "sources",
}
OPTIONAL_KEYS = {"ros_joint_names", "ros_ee_frame"}  # the built-in robots give both
GAIN_KEYS = {
    "translational_stiffness_N_per_m",
    "rotational_stiffness_Nm_per_rad",
    "nullspace_stiffness_Nm_per_rad",
}

# Float64 kinematics: MuJoCo and the numpy DH chain below both compose a handful of rigid
# transforms in double precision (error ~1e-15). The only possible disagreement is the rounding
# of the numbers written in the XML; lengths are exact decimals and the +-pi/2 quaternions are
# written to 16 digits (0.7071067811865476), so anything above 1e-6 (m, or rotation-matrix
# entry) means a wrong frame, not round-off.
FK_TOL = 1e-6
N_RANDOM_POSTURES = 5


def _ids(paths):
    return [str(p.parent.relative_to(REPO)) for p in paths]


@functools.cache
def _load(yaml_path: Path):
    meta = yaml.safe_load(yaml_path.read_text())
    model = mujoco.MjModel.from_xml_path(str(yaml_path.parent / meta["model"]))
    return meta, model


def _by_name(name: str) -> Path:
    for p in ROBOT_YAMLS:
        if p.parent.name == name:
            return p
    raise AssertionError(f"no robot.yaml for {name!r}")


# --------------------------------------------------------------------------- metadata + model


def test_expected_robots_present():
    names = {p.parent.name for p in ROBOT_YAMLS}
    assert EXPECTED <= names, f"missing robot.yaml for {sorted(EXPECTED - names)}"


@pytest.mark.parametrize("yaml_path", ROBOT_YAMLS, ids=_ids(ROBOT_YAMLS))
def test_metadata_schema(yaml_path):
    meta = yaml.safe_load(yaml_path.read_text())
    assert isinstance(meta, dict)
    assert SCHEMA_KEYS <= set(meta) <= SCHEMA_KEYS | OPTIONAL_KEYS, f"keys: {set(meta)}"
    if yaml_path.parent.parent == REPO / "assets":
        assert OPTIONAL_KEYS <= set(meta)  # built-in: robot-side files key joints by these
    assert meta["name"] == yaml_path.parent.name
    assert isinstance(meta["description"], str) and meta["description"].strip()
    assert (yaml_path.parent / meta["model"]).is_file()
    assert isinstance(meta["ee_site"], str)
    n = len(meta["q0_rad"])
    for key in ("torque_limits_Nm", "velocity_limits_rad_s"):
        vals = np.asarray(meta[key], dtype=float)
        assert vals.shape == (n,), key
        assert np.all(np.isfinite(vals)) and np.all(vals > 0), key
    assert np.all(np.isfinite(np.asarray(meta["q0_rad"], dtype=float)))
    assert set(meta["gain_bounds"]) == GAIN_KEYS
    for key, bounds in meta["gain_bounds"].items():
        lo, hi = (float(b) for b in bounds)
        assert len(bounds) == 2 and 0.0 <= lo <= hi and np.isfinite(hi), key
    assert isinstance(meta["sources"], list) and meta["sources"]
    assert all(isinstance(s, str) and s.strip() for s in meta["sources"])


@pytest.mark.parametrize("yaml_path", ROBOT_YAMLS, ids=_ids(ROBOT_YAMLS))
def test_model_matches_metadata(yaml_path):
    meta, m = _load(yaml_path)
    q0 = np.asarray(meta["q0_rad"], dtype=float)
    tau = np.asarray(meta["torque_limits_Nm"], dtype=float)
    n = len(q0)

    assert m.nq == m.nv == n == m.nu == m.njnt
    assert m.opt.timestep == pytest.approx(0.001)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_allclose(m.opt.gravity, [0.0, 0.0, -9.81])

    # joints: hinge/slide only, one dof each, hinge axis = body z through the body origin
    allowed = {mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE}
    assert all(int(t) in allowed for t in m.jnt_type)
    for j in range(m.njnt):
        assert m.jnt_dofadr[j] == j and m.jnt_qposadr[j] == j
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            np.testing.assert_array_equal(m.jnt_axis[j], [0.0, 0.0, 1.0])
            np.testing.assert_array_equal(m.jnt_pos[j], [0.0, 0.0, 0.0])
    assert np.all(m.dof_frictionloss == 0.0)

    # one motor per joint, in joint order, gear 1, ctrlrange = +-torque limit
    for i in range(m.nu):
        assert m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[i, 0] == i
        np.testing.assert_array_equal(m.actuator_gear[i], [1, 0, 0, 0, 0, 0])
        assert m.actuator_ctrllimited[i]
    np.testing.assert_allclose(m.actuator_ctrlrange, np.stack([-tau, tau], axis=1), atol=1e-12)

    # keyframe "home" = q0, within the joint limits
    k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    assert k >= 0, "keyframe 'home' missing"
    np.testing.assert_allclose(m.key_qpos[k], q0, atol=1e-12)
    lim = m.jnt_limited.astype(bool)
    assert np.all(q0[lim] >= m.jnt_range[lim, 0]) and np.all(q0[lim] <= m.jnt_range[lim, 1])

    # end-effector site
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, meta["ee_site"]) >= 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange") >= 0

    # collisions off everywhere
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)

    # moving bodies have positive mass and inertia
    assert np.all(m.body_mass[1:] > 0.0)
    assert np.all(m.body_inertia[1:] > 0.0)


@pytest.mark.parametrize("yaml_path", ROBOT_YAMLS, ids=_ids(ROBOT_YAMLS))
def test_mass_matrix_and_jacobian_at_q0(yaml_path):
    meta, m = _load(yaml_path)
    d = mujoco.MjData(m)
    d.qpos[:] = meta["q0_rad"]
    mujoco.mj_forward(m, d)

    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    np.testing.assert_allclose(M, M.T, atol=1e-12)
    assert np.linalg.eigvalsh(M).min() > 0.0, "M(q0) not positive definite"

    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, meta["ee_site"])
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, site)
    sigma = np.linalg.svd(np.vstack([jacp, jacr]), compute_uv=False)
    assert sigma.size == 6 and sigma.min() > 0.05, f"q0 close to singular: sigma = {sigma}"


# --------------------------------------------------------------------------- DH kinematics


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x=0.0, y=0.0, z=0.0):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def fk_modified_dh(a, d, alpha, q, flange_d=0.0):
    """Craig: T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i); then Tz(flange_d)."""
    T = np.eye(4)
    for ai, di, al, qi in zip(a, d, alpha, q, strict=True):
        T = T @ _rot_x(al) @ _trans(x=ai) @ _rot_z(qi) @ _trans(z=di)
    return T @ _trans(z=flange_d)


def fk_standard_dh(a, d, alpha, q):
    """Denavit-Hartenberg: T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    T = np.eye(4)
    for ai, di, al, qi in zip(a, d, alpha, q, strict=True):
        T = T @ _rot_z(qi) @ _trans(z=di) @ _trans(x=ai) @ _rot_x(al)
    return T


PI2 = np.pi / 2

# Franka Emika Panda, modified DH (FCI documentation), flange 0.107 m along z7.
PANDA_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
PANDA_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
PANDA_ALPHA = [0.0, -PI2, PI2, PI2, -PI2, PI2, PI2]
PANDA_FLANGE = 0.107

# KUKA LBR iiwa 14 R820, standard DH (last row includes the 0.126 m flange).
IIWA_A = [0.0] * 7
IIWA_D = [0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126]
IIWA_ALPHA = [-PI2, PI2, PI2, -PI2, -PI2, PI2, 0.0]

# UR5e, standard DH as published by Universal Robots; frame 6 is the tool flange.
UR5E_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
UR5E_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
UR5E_ALPHA = [PI2, 0.0, 0.0, PI2, -PI2, 0.0]


def _panda_fk(q):
    return fk_modified_dh(PANDA_A, PANDA_D, PANDA_ALPHA, q, PANDA_FLANGE)


def _panda_rail_fk(q):
    return _trans(x=q[0]) @ _panda_fk(q[1:])


def _iiwa_fk(q):
    return fk_standard_dh(IIWA_A, IIWA_D, IIWA_ALPHA, q)


def _arm6_fk(q):
    return fk_standard_dh(UR5E_A, UR5E_D, UR5E_ALPHA, q)


DH_MODELS = {
    "panda": _panda_fk,
    "panda_rail": _panda_rail_fk,
    "iiwa14": _iiwa_fk,
    "arm6": _arm6_fk,
}


def _postures(meta, m):
    """All zeros, q0, and N_RANDOM_POSTURES fixed random postures inside the joint limits."""
    rng = np.random.default_rng(20190801)
    lo, hi = m.jnt_range[:, 0].copy(), m.jnt_range[:, 1].copy()
    unlimited = ~m.jnt_limited.astype(bool)
    lo[unlimited], hi[unlimited] = -np.pi, np.pi
    qs = [("zeros", np.zeros(m.nq)), ("q0", np.asarray(meta["q0_rad"], dtype=float))]
    qs += [(f"random{i}", rng.uniform(lo, hi)) for i in range(N_RANDOM_POSTURES)]
    return qs


@pytest.mark.parametrize("name", sorted(DH_MODELS))
def test_flange_pose_matches_dh_table(name):
    meta, m = _load(_by_name(name))
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    fk = DH_MODELS[name]
    for label, q in _postures(meta, m):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = fk(q)
        np.testing.assert_allclose(
            d.site_xpos[site], T[:3, 3], rtol=0, atol=FK_TOL, err_msg=f"{name} {label} position"
        )
        np.testing.assert_allclose(
            d.site_xmat[site].reshape(3, 3),
            T[:3, :3],
            rtol=0,
            atol=FK_TOL,
            err_msg=f"{name} {label} rotation",
        )


def test_panda_reference_poses():
    """Spot values of the DH chain itself (guards against a shared error in both FKs)."""
    np.testing.assert_allclose(_panda_fk(np.zeros(7))[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(
        _panda_fk(np.zeros(7))[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12
    )
    np.testing.assert_allclose(_iiwa_fk(np.zeros(7))[:3, 3], [0.0, 0.0, 1.306], atol=1e-12)
    # UR5e at zero: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    np.testing.assert_allclose(_arm6_fk(np.zeros(6))[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
