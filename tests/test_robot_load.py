"""load_robot on MJCF files laid out like widely used public models (issue 10).

Fixtures (tests/assets/panda_public, tests/assets/gen3_public; no robot.yaml, so test_assets
leaves them alone): a Panda-like arm with ``position`` servos (kp, kv, ctrlrange in radians,
forcerange), mesh visual and collision geoms and no site; the same arm with a hand (two finger
slide joints, a tendon, a joint equality, ``general`` actuators incl. one on the tendon); a
Gen3-like arm with continuous joints, ``position`` servos and a ``pinch_site``.

Every check of the plant is against MuJoCo C on the ORIGINAL file, compiled here with
``mujoco.MjModel.from_xml_path`` (not through nsi_jax), fingers at their keyframe values.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest
import yaml
from conftest import FIXTURES

import nsi_jax
from nsi_jax import RobotFileNotFoundError, RobotModelError, cli
from nsi_jax.cli import options as robot_cli
from nsi_jax.cli.robot import format_report
from nsi_jax.runtime import cache

PANDA_DIR = FIXTURES / "panda_public"
ARM = PANDA_DIR / "panda_arm.xml"
HAND = PANDA_DIR / "panda_hand.xml"
GEN3 = FIXTURES / "gen3_public" / "gen3.xml"

PANDA_TAU = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
# id: (file, load_robot options, expected torque limits = the actuators' forcerange [Nm])
CASES = {
    "panda_arm": (ARM, {"ee": "link7", "ee_offset_m": (0.0, 0.0, 0.107)}, PANDA_TAU),
    "panda_hand": (HAND, {"ee": "hand", "ee_offset_m": (0.0, 0.0, 0.1034)}, PANDA_TAU),
    "gen3": (GEN3, {"ee": "pinch_site"}, [39.0, 39.0, 39.0, 39.0, 9.0, 9.0, 9.0]),
}
IDS = list(CASES)

# Float64 rigid-body algebra on the same inertial data: the plant differs from the original only
# by where the welded finger bodies' poses are written (baked from the original's world poses,
# composed in double precision, error ~1e-16 per transform). 1e-9 is far above that round-off
# and far below any physical difference (a finger's 15 g at 1 mm changes g by ~1.5e-4 Nm).
TOL = 1e-9

_LOADED: dict[str, nsi_jax.Robot] = {}


def _robot(case: str) -> nsi_jax.Robot:
    if case not in _LOADED:
        path, opts, _ = CASES[case]
        _LOADED[case] = nsi_jax.load_robot(path, **opts)
    return _LOADED[case]


def _original(path: Path) -> tuple[mujoco.MjModel, np.ndarray]:
    """The original model and its keyframe "home" qpos (the held values)."""
    m = mujoco.MjModel.from_xml_path(str(path))
    k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    return m, m.key_qpos[k].copy()


def _c_terms(m: mujoco.MjModel, qpos: np.ndarray, dofs: np.ndarray, ee_body: int, point_fn):
    """(M, J, g) of the dofs ``dofs`` in model ``m`` at ``qpos`` (MuJoCo C, float64).
    ``point_fn(d)`` gives the world point of the Jacobian (on ``ee_body``)."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)  # qvel = 0: qfrc_bias = g
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jp, jr, point_fn(d), ee_body)
    J = np.vstack([jp, jr])
    return M[np.ix_(dofs, dofs)], J[:, dofs], d.qfrc_bias[dofs].copy()


def _ee_point_original(case: str, m: mujoco.MjModel):
    _, opts, _ = CASES[case]
    obj = mujoco.mjtObj
    s = mujoco.mj_name2id(m, obj.mjOBJ_SITE, opts["ee"])
    if s >= 0:
        return int(m.site_bodyid[s]), lambda d: d.site_xpos[s].copy()
    b = mujoco.mj_name2id(m, obj.mjOBJ_BODY, opts["ee"])
    off = np.asarray(opts.get("ee_offset_m", (0, 0, 0)), float)
    return b, lambda d: d.xpos[b] + d.xmat[b].reshape(3, 3) @ off


# --------------------------------------------------------------------------- the plant


@pytest.mark.parametrize("case", IDS)
def test_arm_is_seven_joints_without_actuators(case):
    r = _robot(case)
    orig, _ = _original(CASES[case][0])
    assert r.n == 7 and r.mj_model.nv == r.mj_model.nq == 7
    assert r.mj_model.nu == 0 and r.mj_model.ntendon == 0 and r.mj_model.neq == 0
    assert len(r.report.actuators) == orig.nu  # every actuator recorded, then deleted
    if case == "panda_hand":
        assert r.joint_names == tuple(f"joint{i}" for i in range(1, 8))
        assert dict(r.report.held_joints) == {"finger_joint1": (0.04,), "finger_joint2": (0.04,)}
        assert r.report.removed[:2] == (
            "tendon 'split' (held parts only)",
            "equality joint #0 (held joints only)",
        )


@pytest.mark.parametrize("case", IDS)
def test_no_actuator_force_in_the_plant(case):
    """The original's servos push at home with ctrl = 0 (what the issue saw: they fight the
    law); the plant has none: qfrc_actuator is exactly 0 at random states."""
    r = _robot(case)
    orig, home = _original(CASES[case][0])
    d = mujoco.MjData(orig)
    d.qpos[:] = home
    mujoco.mj_forward(orig, d)
    assert np.max(np.abs(d.qfrc_actuator)) > 1.0  # [Nm]: the test could fail
    rng = np.random.default_rng(0)
    dp = mujoco.MjData(r.mj_model)
    for _ in range(5):
        dp.qpos[:] = r.q0 + rng.uniform(-0.3, 0.3, 7)
        dp.qvel[:] = rng.uniform(-1, 1, 7)
        mujoco.mj_forward(r.mj_model, dp)
        assert np.all(dp.qfrc_actuator == 0.0)
    assert r.data_template.ctrl.shape == (0,)


@pytest.mark.parametrize("case", IDS)
def test_torque_limits_are_the_forcerange(case):
    r = _robot(case)
    np.testing.assert_array_equal(r.torque_limits, CASES[case][2])
    assert all("forcerange" in s for s in r.report.torque_limit_sources)


@pytest.mark.parametrize("case", IDS)
def test_M_J_g_equal_the_original_with_fingers_held(case):
    r = _robot(case)
    path = CASES[case][0]
    orig, home = _original(path)
    dofs = np.array([orig.jnt_dofadr[orig.joint(j).id] for j in r.joint_names])
    qadr = np.array([orig.jnt_qposadr[orig.joint(j).id] for j in r.joint_names])
    ee_body, point = _ee_point_original(case, orig)
    site = r.ee_site_id
    rng = np.random.default_rng(1)
    for _ in range(4):
        q = r.q0 + rng.uniform(-0.5, 0.5, 7)
        qpos = home.copy()
        qpos[qadr] = q
        M0, J0, g0 = _c_terms(orig, qpos, dofs, ee_body, point)
        M1, J1, g1 = _c_terms(
            r.mj_model, q, np.arange(7), r.ee_body_id, lambda d: d.site_xpos[site].copy()
        )
        np.testing.assert_allclose(M1, M0, rtol=0, atol=TOL)
        np.testing.assert_allclose(J1, J0, rtol=0, atol=TOL)
        np.testing.assert_allclose(g1, g0, rtol=0, atol=TOL)
        if case == "panda_hand":  # the fingers' mass is in g: without them g differs
            assert np.max(np.abs(g0)) > 1.0


def test_nsi_jax_gravity_of_the_welded_hand():
    """nsi_jax's closed-form g(q) (subtree masses) sees the welded fingers: equals the
    original's qfrc_bias, float64 MJX on data from MuJoCo C."""
    from nsi_jax.plant import dynamics
    from nsi_jax.plant._mjx import mjx

    r = _robot("panda_hand")
    orig, home = _original(HAND)
    qadr = np.array([orig.jnt_qposadr[orig.joint(j).id] for j in r.joint_names])
    dofs = np.array([orig.jnt_dofadr[orig.joint(j).id] for j in r.joint_names])
    q = r.q0 + 0.2
    qpos = home.copy()
    qpos[qadr] = q
    _, _, g0 = _c_terms(orig, qpos, dofs, 0, lambda d: np.zeros(3))
    with jax.enable_x64(True):
        r64 = r.astype("float64")
        d = mujoco.MjData(r.mj_model)
        d.qpos[:] = q
        mujoco.mj_forward(r.mj_model, d)
        g = dynamics.gravity_torque(r64, r64.mjx_model, mjx.put_data(r.mj_model, d))
        np.testing.assert_allclose(np.asarray(g), g0, rtol=0, atol=TOL)


def test_ee_body_offset_and_site():
    r = _robot("panda_hand")
    orig, home = _original(HAND)
    d0 = mujoco.MjData(orig)
    d0.qpos[:] = home
    mujoco.mj_kinematics(orig, d0)
    b = orig.body("hand").id
    want = d0.xpos[b] + d0.xmat[b].reshape(3, 3) @ np.array([0, 0, 0.1034])
    d = mujoco.MjData(r.mj_model)
    d.qpos[:] = r.q0
    mujoco.mj_kinematics(r.mj_model, d)
    assert r.ee_site == "nsi_jax_ee"
    np.testing.assert_allclose(d.site_xpos[r.ee_site_id], want, atol=1e-12)
    np.testing.assert_allclose(d.site_xmat[r.ee_site_id], d0.xmat[b], atol=1e-12)


def test_gen3_continuous_joints_unlimited():
    r = _robot("gen3")
    unlimited = np.isinf(r.q_limits).all(axis=1)
    np.testing.assert_array_equal(unlimited, [True, False, True, False, True, False, True])
    assert "continuous" in format_report(r)


def test_contacts_off_by_default_kept_on_request():
    orig, _ = _original(HAND)
    collidable = int(np.sum((orig.geom_contype != 0) | (orig.geom_conaffinity != 0)))
    r = _robot("panda_hand")
    assert collidable > 0 and r.report.contact_geoms_disabled == collidable
    assert not np.any(r.mj_model.geom_contype) and not np.any(r.mj_model.geom_conaffinity)
    kept = nsi_jax.load_robot(HAND, ee="hand", contacts=True)
    assert kept.report.contacts_kept
    assert int(np.sum(kept.mj_model.geom_contype != 0)) == int(np.sum(orig.geom_contype != 0))


def test_joints_override_holds_the_rest():
    r = nsi_jax.load_robot(GEN3, ee="pinch_site", joints=[f"joint_{i}" for i in range(1, 7)])
    assert r.n == 6 and r.joint_names[-1] == "joint_6"
    ((name, value),) = r.report.held_joints
    assert name == "joint_7" and value == pytest.approx((1.57079633,))


def test_held_hinge_with_anchor_offset_and_ref(tmp_path):
    """Welding bakes the held joint's full transform (anchor off the body origin, ref != 0)."""
    p = _write_variant(
        tmp_path,
        GEN3,
        lambda s: s.replace(
            '<joint name="joint_7"', '<joint name="joint_7" pos="0.01 0.02 0" ref="0.3"'
        ),
    )
    r = nsi_jax.load_robot(p, ee="pinch_site", joints=[f"joint_{i}" for i in range(1, 7)])
    orig, home = _original(p)
    dofs = np.arange(6)
    s, site = orig.site("pinch_site").id, r.ee_site_id
    rng = np.random.default_rng(2)
    for _ in range(3):
        q = r.q0 + rng.uniform(-0.5, 0.5, 6)
        qpos = home.copy()
        qpos[:6] = q
        want = _c_terms(orig, qpos, dofs, int(orig.site_bodyid[s]), lambda d: d.site_xpos[s].copy())
        got = _c_terms(r.mj_model, q, dofs, r.ee_body_id, lambda d: d.site_xpos[site].copy())
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=TOL)


# --------------------------------------------------------------------------- closed loop

CLOSED_LOOP_EPISODES = 16  # one compiled program per fixture; the README quotes 256 via the CLI
# 4 s: pushes end by 1.2 s; the slowest default-gain recovery seen on these fixtures decays by
# ~0.7 per 0.2 s from a ~30 mm peak, i.e. under 1 mm ~2 s after the push.
CLOSED_LOOP_SPEC = dict(duration_s=4.0, settle_band_m=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["panda_hand", "gen3"])
def test_pushed_episodes_converge_back_below_1mm(case):
    """Default gains bring pushed episodes back inside 1 mm. ~25 s of CPU per fixture (one
    program compile each), so the suite runs the two structurally different plants; panda_arm
    (the same arm without the welded hand, its M, J, g checked above) runs via the CLI for the
    README figures."""
    from nsi_jax.simulation import engine
    from nsi_jax.simulation.episodes import EpisodeSpec, TimingSpec

    r = _robot(case)
    spec = EpisodeSpec(
        timing=TimingSpec(duration_s=CLOSED_LOOP_SPEC["duration_s"]),
        settle_band_m=CLOSED_LOOP_SPEC["settle_band_m"],
    )
    res = engine.simulate(
        r, nsi_jax.Gains.default(r), spec, jax.random.key(0), CLOSED_LOOP_EPISODES, chunk_size=16
    )
    m = res.metrics
    assert not np.any(m.diverged)
    assert np.median(m.peak_pos_m) > 5e-3  # the pushes did move the end-effector [m]
    assert np.all(m.settled)  # back inside the 1 mm band and stayed there
    assert np.max(res.envelope[:, -1, 0]) < 1e-3  # last 10 ms window, |e_p| [m]


# --------------------------------------------------------------------------- bad models


def _no_actuators(text: str) -> str:
    text = re.sub(r"<actuator>.*</actuator>", "", text, flags=re.S)
    return re.sub(r'\sctrl="[^"]*"', "", text)  # the keyframe's ctrl too


def _write_variant(tmp_path: Path, src: Path, edit) -> Path:
    """Copy ``src`` (with its meshes folder) into tmp_path with ``edit(text)`` applied."""
    if (src.parent / "meshes").is_dir():
        shutil.copytree(src.parent / "meshes", tmp_path / "meshes")
    p = tmp_path / src.name
    p.write_text(edit(src.read_text()))
    return p


def test_no_ee_frame(tmp_path):
    with pytest.raises(RobotModelError, match=r"no end-effector frame.*pass ee_site=SITE or ee="):
        nsi_jax.load_robot(HAND)
    with pytest.raises(
        RobotModelError, match=r"site 'tool' not in model.*body of.*'hand'.*ee_offset_m"
    ):
        nsi_jax.load_robot(HAND, ee="tool")


def test_no_torque_limit_anywhere(tmp_path):
    p = _write_variant(tmp_path, GEN3, _no_actuators)
    with pytest.raises(
        RobotModelError, match=r"no torque limit for joint\(s\) \['joint_1'.*torque_limits_Nm"
    ):
        nsi_jax.load_robot(p, ee="pinch_site")


def test_actuatorfrcrange_is_the_last_resort(tmp_path):
    def edit(s):
        s = _no_actuators(s)
        return s.replace(
            'damping="0.1" armature="0.1"', 'damping="0.1" armature="0.1" actuatorfrcrange="-30 30"'
        )

    r = nsi_jax.load_robot(_write_variant(tmp_path, GEN3, edit), ee="pinch_site")
    np.testing.assert_array_equal(r.torque_limits, 30.0)
    assert r.report.torque_limit_sources[0] == "joint 'joint_1' actuatorfrcrange"


def test_free_base(tmp_path):
    p = _write_variant(
        tmp_path,
        GEN3,
        lambda s: s.replace(
            '<body name="base_link">', '<body name="base_link"><freejoint name="float"/>'
        ),
    )
    with pytest.raises(
        RobotModelError, match=r"'float'.*free joint on the chain.*floating base.*remove"
    ):
        nsi_jax.load_robot(p, ee="pinch_site")


def test_fewer_than_six_arm_joints():
    with pytest.raises(
        RobotModelError, match=r"has 4 joints on the chain.*at least 6.*ee further out"
    ):
        nsi_jax.load_robot(GEN3, ee="forearm_link")


def test_missing_mesh_then_drop(tmp_path):
    p = tmp_path / HAND.name
    shutil.copy(HAND, p)  # no meshes/ next to it
    with pytest.raises(
        RobotFileNotFoundError, match=r"link_visual.obj' not found.*meshes='drop'.*--drop-meshes"
    ):
        nsi_jax.load_robot(p, ee="hand")
    r = nsi_jax.load_robot(p, ee="hand", ee_offset_m=(0, 0, 0.1034), meshes="drop")
    orig, _ = _original(HAND)
    assert r.report.mesh_geoms_dropped == int(np.sum(orig.geom_type == mujoco.mjtGeom.mjGEOM_MESH))
    # explicit <inertial> everywhere: the same dynamics as with the meshes
    d0, d1 = mujoco.MjData(_robot("panda_hand").mj_model), mujoco.MjData(r.mj_model)
    for m, d in ((_robot("panda_hand").mj_model, d0), (r.mj_model, d1)):
        d.qpos[:] = r.q0
        mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d1.qfrc_bias, d0.qfrc_bias, atol=TOL)


def test_dropped_meshes_warn_about_bodies_without_inertial(tmp_path):
    text = HAND.read_text()
    link7 = re.search(r'(<body name="link7".*?\n)(\s*<inertial [^>]*/>\n)', text, flags=re.S)
    p = tmp_path / HAND.name
    p.write_text(text.replace(link7.group(0), link7.group(1)))  # link7 without <inertial>
    r = nsi_jax.load_robot(p, ee="hand", meshes="drop")
    (w,) = r.report.warnings
    assert w.startswith("body 'link7' has no <inertial> and lost 2 mesh geom(s)")


def test_sensors_are_removed(tmp_path):
    sensors = (
        '<sensor><jointpos joint="finger_joint1"/><actuatorfrc actuator="actuator1"/>'
        '<tendonpos tendon="split"/></sensor>\n  <actuator>'
    )
    p = _write_variant(tmp_path, HAND, lambda s: s.replace("<actuator>", sensors, 1))
    r = nsi_jax.load_robot(p, ee="hand")
    assert r.mj_model.nsensor == 0 and "3 sensor(s)" in r.report.removed


def test_joint_list_not_a_chain():
    joints = [f"joint{i}" for i in range(1, 7)] + ["finger_joint1"]
    with pytest.raises(RobotModelError, match=r"'finger_joint1' is not on the chain.*not a chain"):
        nsi_jax.load_robot(HAND, ee="hand", joints=joints)


def test_equality_coupling_arm_to_held_part(tmp_path):
    p = _write_variant(
        tmp_path,
        HAND,
        lambda s: s.replace(
            "</equality>",
            '  <joint name="bad" joint1="joint7" joint2="finger_joint1"/>\n  </equality>',
        ),
    )
    with pytest.raises(RobotModelError, match=r"equality constraint 'bad'.*couples the arm"):
        nsi_jax.load_robot(p, ee="hand")


def test_free_joint_off_the_chain_is_held(tmp_path):
    box = (
        '<body name="box" pos="1 0 0.5"><freejoint name="box_free"/>'
        '<geom type="box" size=".05 .05 .05"/></body>'
    )

    def edit(s):
        s = s.replace('<geom name="floor"', box + '\n    <geom name="floor"')
        return s.replace('qpos="0 0.26179939', 'qpos="1 0 0.5 1 0 0 0 0 0.26179939')

    r = nsi_jax.load_robot(_write_variant(tmp_path, GEN3, edit), ee="pinch_site")
    assert r.n == 7 and dict(r.report.held_joints)["box_free"] == (1, 0, 0.5, 1, 0, 0, 0)
    assert any("free joint 'box_free'" in w for w in r.report.warnings)


def test_tendon_coupling_arm_and_held_joints(tmp_path):
    bad = (
        '<fixed name="spring" stiffness="10"><joint joint="joint7" coef="1"/>'
        '<joint joint="finger_joint1" coef="1"/></fixed>'
    )
    p = _write_variant(tmp_path, HAND, lambda s: s.replace("</tendon>", bad + "\n  </tendon>"))
    with pytest.raises(
        RobotModelError, match=r"tendon 'spring' couples arm joints to held.*remove it"
    ):
        nsi_jax.load_robot(p, ee="hand")


# --------------------------------------------------------------------------- CLI


def test_inspect_prints_what_was_understood(capsys):
    assert (
        cli.main(["robot", "inspect", str(HAND), "--ee", "hand", "--ee-offset", "0", "0", "0.1034"])
        == 0
    )
    out = capsys.readouterr().out
    for text in (
        "n = 7 joints (r = 1)",
        "finger_joint1=0.04, finger_joint2=0.04",
        "actuator 'actuator5' forcerange",
        "8 neutralized",
        "disabled on 12 collidable geom(s)",
        "tendon 'split'",
        "sqrt(det(J J^T)) at q0",
    ):
        assert text in out


def test_inspect_error_is_one_line(capsys):
    assert cli.main(["robot", "inspect", str(HAND)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--robot: no end-effector frame" in err and "ee=" in err


def test_init_writes_a_reloadable_robot_yaml(tmp_path, capsys):
    out = tmp_path / "robot.yaml"
    argv = ["robot", "init", str(GEN3), "--ee", "pinch_site", "-o", str(out), "--name", "gen3"]
    assert cli.main(argv) == 0
    meta = yaml.safe_load(out.read_text())
    assert meta["ee"] == "pinch_site" and meta["torque_limits_Nm"] == CASES["gen3"][2]
    r = nsi_jax.load_robot(out)
    np.testing.assert_array_equal(r.torque_limits, CASES["gen3"][2])
    np.testing.assert_allclose(r.q0, _robot("gen3").q0, atol=1e-9)
    assert r.report.torque_limit_sources[0] == "robot.yaml torque_limits_Nm"
    capsys.readouterr()
    assert cli.main(argv) == 2  # exists: refused without --force
    assert "--force" in capsys.readouterr().err
    assert cli.main([*argv, "--force"]) == 0


@pytest.fixture
def _test_cache(monkeypatch):
    """The CLI's compilation cache = the test suite's (as in test_cli)."""
    from conftest import ROOT

    monkeypatch.setenv(
        cache.CACHE_ENV, os.environ.get("NSI_JAX_TEST_CACHE", str(ROOT / ".jax_cache"))
    )


@pytest.mark.usefixtures("_test_cache")
def test_simulate_and_tune_load_with_the_robot_options(tmp_path, capsys):
    """The options reach load_robot: a wrong --ee / --joints fails there, before any compile."""
    from tuning.cli import main as tuning_main

    sim = ["simulate", "--robot", str(HAND), "--episodes", "2", "--out", str(tmp_path / "s")]
    assert cli.main([*sim, "--ee", "nope"]) == 2
    assert "--robot: site 'nope' not in model" in capsys.readouterr().err
    assert cli.main([*sim, "--ee", "hand", "--joints", "joint1", "finger_joint1"]) == 2
    assert "'finger_joint1' is not on the chain" in capsys.readouterr().err
    tune = ["tune", "--robot", str(GEN3), "--out", str(tmp_path / "t")]
    assert tuning_main([*tune, "--ee", "forearm_link"]) == 2
    assert "has 4 joints on the chain" in capsys.readouterr().err
    assert robot_cli.CLI_OPTIONS == {}  # reset after each command


def test_every_robot_command_takes_ee_and_joints():
    from tuning.cli import EXTENSION

    p = cli.build_parser((EXTENSION,))
    for cmd in (["simulate", "--out", "x"], ["tune", "--out", "x"]):
        args = p.parse_args(
            [*cmd, "--robot", str(HAND), "--ee", "hand", "--joints", "joint1,joint2"]
        )
        assert robot_cli.robot_options(args) == {"ee": "hand", "joints": ("joint1", "joint2")}
