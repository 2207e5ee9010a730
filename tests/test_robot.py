"""load_robot: built-ins, metadata, and every documented error."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

import nsi_jax
from nsi_jax import RobotFileNotFoundError, RobotModelError

CHAIN = """
<mujoco>
  <worldbody>
    {bodies}
  </worldbody>
</mujoco>
"""


def _chain_xml(n: int, joint_type: str = "hinge", site: str = "ee") -> str:
    inner = f'<site name="{site}" pos="0.1 0 0"/>'
    for i in reversed(range(n)):
        jt = joint_type if i == 0 else "hinge"
        axis = "" if jt in ("free", "ball") else ' axis="0 1 0"'
        inner = (
            f'<body name="b{i}" pos="0.1 0 0"><joint name="j{i}" type="{jt}"{axis}/>'
            f'<geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.02"/>{inner}</body>'
        )
    return CHAIN.format(bodies=inner)


def test_builtin_robots_listed():
    names = nsi_jax.builtin_robots()
    assert "panda" in names and "iiwa14" in names


@pytest.mark.parametrize("name", ["panda", "iiwa14"])
def test_builtin_loads_with_metadata(name):
    r = nsi_jax.load_robot(name)
    assert r.n == 7 and r.r == 1
    assert r.ee_site == "flange"
    assert r.q0.shape == (7,)
    assert np.all(r.torque_limits > 0)
    assert np.all((r.q0 >= r.q_limits[:, 0]) & (r.q0 <= r.q_limits[:, 1]))
    assert set(r.gain_bounds) == {
        "translational_stiffness_N_per_m",
        "rotational_stiffness_Nm_per_rad",
        "nullspace_stiffness_Nm_per_rad",
    }


def test_panda_torque_limits():
    r = nsi_jax.load_robot("panda")
    np.testing.assert_array_equal(r.torque_limits, [87, 87, 87, 87, 12, 12, 12])


def test_unknown_name_lists_known():
    with pytest.raises(RobotModelError, match=r"unknown robot 'ur99'.*panda"):
        nsi_jax.load_robot("ur99")


def test_missing_file(tmp_path):
    with pytest.raises(RobotFileNotFoundError, match="does not exist"):
        nsi_jax.load_robot(tmp_path / "nope.xml")


def test_parse_error_carries_mujoco_message(tmp_path):
    p = tmp_path / "bad.xml"
    p.write_text("<mujoco><worldbody><body><geom type='sphere'/></worldbody></mujoco>")
    with pytest.raises(RobotModelError, match="MuJoCo could not load MJCF") as e:
        nsi_jax.load_robot(p, ee_site="ee")
    assert "XML Error" in str(e.value) or "Error" in str(e.value)


def test_missing_site_lists_sites(tmp_path):
    p = tmp_path / "arm.xml"
    p.write_text(_chain_xml(7, site="tool"))
    with pytest.raises(RobotModelError, match=r"site 'ee' not in model.*\['tool'\]"):
        nsi_jax.load_robot(p, ee_site="ee")


def test_bare_xml_needs_site(tmp_path):
    p = tmp_path / "arm.xml"
    p.write_text(_chain_xml(7))
    with pytest.raises(RobotModelError, match="pass ee_site"):
        nsi_jax.load_robot(p)
    # no actuator, no robot.yaml: no torque limit anywhere is an error naming the fix
    with pytest.raises(RobotModelError, match="no torque limit.*torque_limits_Nm"):
        nsi_jax.load_robot(p, ee_site="ee")
    r = nsi_jax.load_robot(p, ee_site="ee", torque_limits_Nm=[5.0] * 7)
    assert r.n == 7 and np.all(r.torque_limits == 5.0)


def test_fewer_than_six_dof(tmp_path):
    p = tmp_path / "arm5.xml"
    p.write_text(_chain_xml(5))
    with pytest.raises(RobotModelError, match="has 5 joints.*at least 6"):
        nsi_jax.load_robot(p, ee_site="ee")


@pytest.mark.parametrize("jtype", ["free", "ball"])
def test_free_and_ball_joints_rejected(tmp_path, jtype):
    p = tmp_path / f"arm_{jtype}.xml"
    p.write_text(_chain_xml(7, joint_type=jtype))
    with pytest.raises(RobotModelError, match=f"is a {jtype} joint.*hinge and slide"):
        nsi_jax.load_robot(p, ee_site="ee")


def test_metadata_unknown_key_named(tmp_path):
    (tmp_path / "arm.xml").write_text(_chain_xml(7))
    (tmp_path / "robot.yaml").write_text(
        textwrap.dedent(
            """
            model: arm.xml
            ee_site: ee
            torqe_limits_Nm: [1, 1, 1, 1, 1, 1, 1]
            """
        )
    )
    with pytest.raises(RobotModelError, match="unknown key.*torqe_limits_Nm"):
        nsi_jax.load_robot(tmp_path)


def test_metadata_wrong_length_named(tmp_path):
    (tmp_path / "arm.xml").write_text(_chain_xml(7))
    (tmp_path / "robot.yaml").write_text("model: arm.xml\nee_site: ee\nq0_rad: [0, 0]\n")
    with pytest.raises(RobotModelError, match="'q0_rad' must be a list of 7"):
        nsi_jax.load_robot(tmp_path)


def test_folder_without_metadata(tmp_path):
    (tmp_path / "arm.xml").write_text(_chain_xml(7))
    with pytest.raises(RobotFileNotFoundError, match="no robot.yaml.*arm.xml"):
        nsi_jax.load_robot(tmp_path)


def test_float64_needs_x64():
    r = nsi_jax.load_robot("panda")
    with pytest.raises(RobotModelError, match="enable_x64"):
        r.astype("float64")


def test_joint_limit_constraints_off_by_default():
    """Limit constraints make MJX run its solver every step; they are opt-in."""
    assert nsi_jax.load_robot("panda").data_template._impl.efc_J.shape[0] == 0
    with_limits = nsi_jax.load_robot("panda", joint_limits=True)
    assert with_limits.data_template._impl.efc_J.shape[0] > 0
