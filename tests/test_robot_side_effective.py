"""The file the robot loads makes it run the gains we simulated (issue 27's defects, each a test).

What each controller does with a file (its parameter declarations and the code that reads them)
is transcribed in ``nsi_jax.robot_formats.declarations`` and the format modules. No jit compile:
conversions use MuJoCo C and numpy. Numbers are compared with ``==`` on the parsed YAML where the
claim is exactness, with rtol 1e-6 (float32 rounding of the written numbers) where it is a
derived quantity.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml
from conftest import get_robot

import nsi_jax
from nsi_jax import cli
from nsi_jax import robot_formats as rf
from nsi_jax.files import families
from nsi_jax.files.gains_io import load_gains, save_gains
from nsi_jax.robot_formats import common, crisp, declarations

FR3 = [f"fr3_joint{i}" for i in range(1, 8)]


def run(argv, capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def params_of(path) -> dict:
    (entry,) = yaml.safe_load(path.read_text()).values()
    return common.flatten(entry["ros__parameters"], str(path))


def write_file(tmp_path, params, name="c.yaml", controller="cartesian_impedance_controller"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({controller: {"ros__parameters": params}}))
    return path


def canonical(tmp_path, robot, gains, name="g.yaml"):
    path = tmp_path / name
    save_gains(path, gains, robot)
    return path


@pytest.fixture(scope="module")
def stiff(panda):
    """Like the default tune's result: 2872 N/m is above crisp's default clamp 900 and above
    Mayr's parameter range 2000; 70 Nm/rad is above crisp's rotational clamp default 60."""
    return nsi_jax.Gains.diagonal(
        panda.n,
        translational=[2872.0, 2500.0, 2000.0],
        rotational=[70.0, 50.0, 40.0],
        nullspace=10.0,
        task_damping="unit_mass",
        null_damping="unit_mass",
    )


# ---- crisp: the stiffness clamp -----------------------------------------------------------


def test_crisp_export_raises_the_clamp_so_the_robot_runs_the_written_stiffness(
    tmp_path, panda, stiff
):
    rsg, ch, _ = rf.convert(stiff, panda, "crisp")
    out = tmp_path / "c.yaml"
    rf.write(out, rsg, panda, prior_changes=ch)
    p = params_of(out)
    assert p["task.k_pos_x"] == 2872.0
    assert p["variable_max_stiffness.translational"] == 2872.0
    assert p["variable_max_stiffness.rotational"] == 70.0
    # what crisp runs from this file (the import models its clamp) is what was exported
    back = rf.read(out, "crisp", panda)
    K = np.diag(np.asarray(back.gains.K_task, np.float64))
    np.testing.assert_array_equal(K, [2872.0, 2500.0, 2000.0, 70.0, 50.0, 40.0])


def test_crisp_import_applies_the_clamp_and_derives_damping_from_the_unclamped_value(
    tmp_path, panda
):
    """A file with k_pos 2000 and no variable_max_stiffness: crisp runs 900 N/m with the
    damping 2 sqrt(2000) of the unclamped parameter."""
    params = {
        "task": {"k_pos_x": 2000.0, "k_pos_y": 500.0, "k_pos_z": 500.0},
        "task.k_rot_x": 30.0,
        "task.k_rot_y": 30.0,
        "task.k_rot_z": 80.0,
        "nullspace.stiffness": 1.0,
    }
    g = rf.read(write_file(tmp_path, params), "crisp", panda).gains
    K = np.diag(np.asarray(g.K_task, np.float64))
    np.testing.assert_array_equal(K, [900.0, 500.0, 500.0, 30.0, 30.0, 60.0])
    assert g.task_damping == "absolute"
    D = np.diag(np.asarray(g.D_task, np.float64))
    np.testing.assert_allclose(D[[0, 5]], [2 * np.sqrt(2000.0), 2 * np.sqrt(80.0)], rtol=1e-6)


def test_crisp_rotation_above_the_clamps_hard_maximum_is_refused_then_clipped(tmp_path, panda):
    g = nsi_jax.Gains.diagonal(panda.n, translational=500.0, rotational=150.0)
    rsg, ch, _ = rf.convert(g, panda, "crisp")
    out = tmp_path / "c.yaml"
    with pytest.raises(nsi_jax.ConfigError, match=r"k_rot_x = 150 .*rotational maximum.* 100"):
        rf.write(out, rsg, panda, prior_changes=ch)
    assert not out.exists()
    changes = rf.write(out, rsg, panda, clip=True, prior_changes=ch)
    assert any("clipped task.k_rot_x: 150 -> 100" in c for c in changes)
    p = params_of(out)
    assert p["task.k_rot_x"] == 100.0 and p["variable_max_stiffness.rotational"] == 100.0


# ---- crisp: null space ----------------------------------------------------------------------


@pytest.mark.parametrize("damping", [-1.0, 0.0])
def test_crisp_round_trip_fr3_names_weights_and_derived_null_damping(
    tmp_path, capsys, panda, damping
):
    """joints fr3_joint1..7, weights != 1, nullspace.damping -1 and 0 (both: derive): the
    canonical null-space damping is 2 sqrt(s w_i) per joint, and export writes the file back."""
    w = [15.0, 15.0, 8.0, 8.0, 8.0, 5.0, 5.0]
    params = {
        "joints": FR3,
        "end_effector_frame": "fr3_hand_tcp",
        "task.k_pos_x": 400.0,
        "task.k_pos_y": 400.0,
        "task.k_pos_z": 400.0,
        "task.k_rot_x": 30.0,
        "task.k_rot_y": 30.0,
        "task.k_rot_z": 30.0,
        "nullspace": {"stiffness": 2.0, "damping": damping},
        "nullspace.weights": {f"{j}.value": wi for j, wi in zip(FR3, w, strict=True)},
    }
    src = write_file(tmp_path, params)
    canon = tmp_path / "g.yaml"
    assert run(["import", str(src), "--format", "crisp", "-o", str(canon)], capsys)[0] == 0
    g = load_gains(canon, panda)
    K_null = np.diag(np.asarray(g.K_null, np.float64))
    np.testing.assert_allclose(K_null, 2.0 * np.array(w), rtol=1e-6)
    from nsi_jax.robot_formats.common import absolute_damping

    D_null = np.diag(absolute_damping(np.diag(K_null), np.asarray(g.D_null), g.null_damping, None))
    np.testing.assert_allclose(D_null, 2 * np.sqrt(2.0 * np.array(w)), rtol=1e-6)
    out = tmp_path / "again.yaml"
    argv = ["export", str(canon), "--format", "crisp", "-o", str(out), "--strict"]
    assert run(argv, capsys)[0] == 0
    assert params_of(out) == params_of(src)


def test_crisp_conversion_derives_per_joint_null_damping_as_crisp_does(tmp_path, panda):
    """Canonical K_n = s w, D_n = 2 sqrt(K_n) per joint (unit mass): crisp holds it exactly with
    nullspace.damping = -1 (the old formula 2 sqrt(s) w_i changed it by up to 350 %)."""
    kn = np.array([20.0, 20.0, 10.0, 10.0, 5.0, 2.0, 1.0])
    g = dataclasses.replace(
        nsi_jax.Gains.diagonal(panda.n, task_damping="unit_mass", null_damping="unit_mass"),
        K_null=np.diag(kn).astype(np.float32),
    )
    rsg, changes, _ = rf.convert(g, panda, "crisp")
    assert not [c for c in changes if "null-space damping" in c], changes
    params, _, _ = rf.to_params(rsg, panda)
    assert params["nullspace.damping"] == -1.0


def test_crisp_task_damping_zero_means_derive(tmp_path, panda):
    params = {f"task.k_{b}_{a}": 30.0 for b in ("pos", "rot") for a in "xyz"}
    params |= {"task.d_pos_x": 0.0, "nullspace.stiffness": 1.0}
    g = rf.read(write_file(tmp_path, params), "crisp", panda).gains
    assert g.task_damping == "unit_mass"  # all six derived: 2 sqrt(K), ratio 1
    np.testing.assert_array_equal(np.asarray(g.D_task), np.ones(6))


def test_crisp_weights_under_names_the_file_does_not_declare_are_refused(tmp_path, panda):
    params = {f"task.k_{b}_{a}": 100.0 for b in ("pos", "rot") for a in "xyz"}
    params |= {"nullspace.stiffness": 1.0, "nullspace.weights.joint1.value": 3.0, "joints": FR3}
    with pytest.raises(nsi_jax.ConfigError, match=r"'joint1' is not one of the joints"):
        rf.read(write_file(tmp_path, params), "crisp", panda)


# ---- crisp: a complete file that loads --------------------------------------------------------


def test_crisp_file_carries_joints_frame_and_world_frame_gains(tmp_path, capsys, panda, stiff):
    src = canonical(tmp_path, panda, stiff)
    out = tmp_path / "c.yaml"
    argv = ["export", str(src), "--format", "crisp", "-o", str(out), "--joint-prefix", "fr3_"]
    argv += ["--ee-frame", "fr3_link8"]
    assert run(argv, capsys)[0] == 0
    p = params_of(out)
    assert p["joints"] == FR3 and p["end_effector_frame"] == "fr3_link8"
    assert p["use_local_jacobian"] is False
    assert not (set(declarations.required("crisp")) - set(p))
    # default: robot.yaml's ROS names of the built-in Panda
    out2 = tmp_path / "c2.yaml"
    assert run(["export", str(src), "--format", "crisp", "-o", str(out2)], capsys)[0] == 0
    assert params_of(out2)["joints"] == list(panda.ros_joint_names)
    assert params_of(out2)["end_effector_frame"] == "panda_link8"


def test_crisp_weights_are_keyed_by_the_ros_joint_names(tmp_path, capsys, panda):
    kn = np.array([20.0, 20.0, 10.0, 10.0, 5.0, 2.0, 1.0])
    g = dataclasses.replace(nsi_jax.Gains.diagonal(panda.n), K_null=np.diag(kn).astype(np.float32))
    src = canonical(tmp_path, panda, g)
    out = tmp_path / "c.yaml"
    argv = ["export", str(src), "--format", "crisp", "-o", str(out), "--joint-prefix", "fr3_"]
    assert run(argv, capsys)[0] == 0
    weights = {k for k in params_of(out) if k.startswith("nullspace.weights.")}
    assert weights == {f"nullspace.weights.{j}.value" for j in FR3}


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("nullspace.regularization", 1e-3, "bounds [1e-06, 0.0001]"),
        ("operational_space_regularization", 2.0, "bounds [0.001, 1]"),
        ("filter.q", 1.5, "bounds [0, 1]"),
        ("nullspace.projector_type", "exact", "must be one of"),
        ("use_friction", 1, "must be true or false"),
        ("joint_limit_repulsion.safe_range", 0.0, "bounds [0.01, 1]"),
    ],
)
def test_crisp_declared_bounds_and_types_are_checked_on_read(tmp_path, panda, key, value, words):
    params = {f"task.k_{b}_{a}": 100.0 for b in ("pos", "rot") for a in "xyz"}
    params |= {"nullspace.stiffness": 1.0, key: value}
    with pytest.raises(nsi_jax.ConfigError, match=key.replace(".", r"\.")) as e:
        rf.read(write_file(tmp_path, params), "crisp", panda)
    assert words in str(e.value)


def test_crisp_regularization_out_of_bounds_is_refused_on_export(tmp_path, panda, stiff):
    """A pinv_damping the controller would refuse to load (kinematic: [1e-6, 1e-4])."""
    rsg, ch, _ = rf.convert(
        stiff, panda, "crisp", source_family="crisp", source_options={"pinv_damping": 1e-3}
    )
    out = tmp_path / "c.yaml"
    with pytest.raises(nsi_jax.ConfigError, match=r"nullspace\.regularization.*1e-06, 0\.0001"):
        rf.write(out, rsg, panda, prior_changes=ch)
    assert not out.exists()


def test_crisp_local_jacobian_with_per_axis_gains_is_refused(tmp_path, panda):
    params = {f"task.k_pos_{a}": v for a, v in zip("xyz", (100.0, 200.0, 300.0), strict=True)}
    params |= {f"task.k_rot_{a}": 10.0 for a in "xyz"}
    params |= {"nullspace.stiffness": 1.0, "use_local_jacobian": True}
    with pytest.raises(nsi_jax.ConfigError, match="use_local_jacobian: true"):
        rf.read(write_file(tmp_path, params), "crisp", panda)
    iso = {f"task.k_pos_{a}": 100.0 for a in "xyz"} | {f"task.k_rot_{a}": 10.0 for a in "xyz"}
    iso |= {"nullspace.stiffness": 1.0, "use_local_jacobian": True}
    rf.read(write_file(tmp_path, iso, "iso.yaml"), "crisp", panda)  # isotropic: same law


def test_real_crisp_config_with_a_namespace_reads(tmp_path, panda):
    """The shape of crisp's shipped configurations: ``/**:`` around the nodes, weights as
    ``<joint>.value`` keys, other controllers beside it (named with --controller-name)."""
    entry = {
        "joints": FR3,
        "end_effector_frame": "fr3_hand_tcp",
        "base_frame": "base",
        "filter": {"q": 0.5, "dq": 0.5, "output_torque": 0.5},
        "task": {f"k_{b}_{a}": v for b, v in (("pos", 400.0), ("rot", 30.0)) for a in "xyz"},
        "nullspace": {"stiffness": 2.0},
        "use_friction": False,
        "use_coriolis_compensation": True,
        "use_local_jacobian": True,
    }
    doc = {
        "/**": {
            "controller_manager": {"ros__parameters": {"update_rate": 1000}},
            "cartesian_impedance_controller": {"ros__parameters": entry},
        }
    }
    path = tmp_path / "controllers.yaml"
    path.write_text(yaml.safe_dump(doc))
    rsg = rf.read(path, "crisp", panda)
    assert rsg.options["coriolis_compensation"] is True
    assert float(np.asarray(rsg.gains.K_task)[0, 0]) == 400.0


# ---- cartesian_impedance_controller (Mayr) -------------------------------------------------


def test_mayr_refusal_blames_its_own_range_not_robot_yaml(tmp_path, capsys, panda, stiff):
    src = canonical(tmp_path, panda, stiff)
    out = tmp_path / "m.yaml"
    argv = ["export", str(src), "--format", "cartesian_impedance_controller", "-o", str(out)]
    code, _, err = run(argv, capsys)
    assert code == 2 and not out.exists()
    assert "is above the cartesian_impedance_controller parameter limit 2000" in err
    assert "robot.yaml" not in err


def test_mayr_refuses_arms_that_do_not_have_7_joints(panda):
    rail = get_robot("panda_rail")
    assert rail.n == 8
    with pytest.raises(nsi_jax.ConfigError, match="hard-coded 7 x 7 identity"):
        rf.convert(nsi_jax.Gains.default(rail), rail, "cartesian_impedance_controller")
    arm6 = get_robot("arm6")
    with pytest.raises(nsi_jax.ConfigError, match="7-joint arms only"):
        rf.convert(nsi_jax.Gains.default(arm6), arm6, "cartesian_impedance_controller")


# ---- franka_ros2 -----------------------------------------------------------------------------


def test_franka_file_with_arm_prefix_reads(tmp_path, panda):
    params = {
        "arm_id": "fr3",
        "arm_prefix": "left",
        "translational_stiffness": 150.0,
        "rotational_stiffness": 10.0,
        "nullspace_stiffness": 20.0,
    }
    rsg = rf.read(write_file(tmp_path, params, controller="c"), "franka_ros2", panda)
    assert float(np.asarray(rsg.gains.K_null)[0, 0]) == 20.0


def test_franka_export_names_the_joints_through_robot_type_and_prefix(tmp_path, capsys, panda):
    g = nsi_jax.Gains.diagonal(panda.n, task_damping="unit_mass", null_damping="unit_mass")
    src = canonical(tmp_path, panda, g)
    out = tmp_path / "f.yaml"
    argv = ["export", str(src), "--format", "franka_ros2", "-o", str(out)]
    assert run([*argv, "--joint-prefix", "left_fr3_"], capsys)[0] == 0
    p = params_of(out)
    assert p["robot_type"] == "fr3" and p["arm_prefix"] == "left"
    out2 = tmp_path / "f2.yaml"
    assert run(["export", str(src), "--format", "franka_ros2", "-o", str(out2)], capsys)[0] == 0
    assert params_of(out2)["robot_type"] == "panda" and params_of(out2)["arm_prefix"] == ""


# ---- one table: defaults and ranges come from the transcribed declarations --------------------


@pytest.mark.parametrize("family", rf.FAMILIES)
def test_shipped_defaults_are_the_declared_defaults(family):
    decl = declarations.declarations(family)
    keys = {
        "franka_ros2": (
            "translational_stiffness",
            "rotational_stiffness",
            "nullspace_stiffness",
        ),
        "crisp": ("task.k_pos_x", "task.k_rot_x", "nullspace.stiffness"),
        "cartesian_impedance_controller": (
            "stiffness.translation.x",
            "stiffness.rotation.x",
            "stiffness.nullspace_stiffness",
        ),
    }[family]
    assert families.DEFAULT_GAINS[family] == tuple(decl[k].default for k in keys)
    mod = rf.format_module(family)
    for p in mod.PARAMS:  # the format module's parameter table agrees with the declarations
        d = decl[p.key]
        assert p.default == d.default, p.key
        if d.bounds is not None:
            assert (p.lo, p.hi) == d.bounds, p.key


@pytest.mark.parametrize("family", rf.FAMILIES)
def test_every_key_an_export_writes_is_declared(tmp_path, panda, family):
    rsg, ch, _ = rf.convert(
        nsi_jax.Gains.diagonal(panda.n, task_damping="unit_mass", null_damping="unit_mass"),
        panda,
        family,
    )
    out = tmp_path / "x.yaml"
    rf.write(out, rsg, panda, prior_changes=ch)
    decl = declarations.declarations(family, crisp.ros_joint_names(panda))
    assert set(params_of(out)) <= set(decl)


def test_edited_gains_of_an_fr3_file_export_under_the_robots_names(tmp_path, capsys, panda):
    """An FR3 crisp file imported for the Panda, its gains then edited: the export writes the
    weights once, under the joints it writes (not the file's old keys beside new ones)."""
    w = [2.0, 2.0, 1.0, 1.0, 1.0, 0.5, 0.5]
    params = {f"task.k_{b}_{a}": 30.0 for b in ("pos", "rot") for a in "xyz"}
    params |= {"joints": FR3, "nullspace.stiffness": 4.0}
    params |= {f"nullspace.weights.{j}.value": wi for j, wi in zip(FR3, w, strict=True)}
    canon = tmp_path / "g.yaml"
    src = write_file(tmp_path, params)
    assert run(["import", str(src), "--format", "crisp", "-o", str(canon)], capsys)[0] == 0
    data = yaml.safe_load(canon.read_text())
    data["task"]["stiffness"]["translational_N_per_m"][0] = 45.0  # the user edits one gain
    canon.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "exported.yaml"
    code, _, err = run(["export", str(canon), "--format", "crisp", "-o", str(out)], capsys)
    assert code == 0, err
    p = params_of(out)
    weights = sorted(k for k in p if k.startswith("nullspace.weights."))
    assert p["joints"] == FR3  # the imported file's names, not robot.yaml's panda_joint*
    assert weights == sorted(f"nullspace.weights.{j}.value" for j in FR3)
