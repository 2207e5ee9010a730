"""Robot-side gain files (nsi_jax.robot_formats, ``nsi-jax export`` / ``import``).

No jit compile here: conversions use MuJoCo C (mj_fullM, mj_jacSite) and numpy; the CLI runs
in-process. Exactness claims are checked with ``==`` on the parsed YAML (no tolerance).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from conftest import ROOT, get_robot

import nsi_jax
from nsi_jax import cli
from nsi_jax import robot_formats as rf
from nsi_jax.files.gains_io import gains_from_dict, gains_to_dict, save_gains
from nsi_jax.law import damping
from nsi_jax.robot_formats import common
from nsi_jax.robot_formats.common import posture_matrices, task_inertia

FAMILIES = rf.FAMILIES

DOCUMENTED = {
    # the gains, and the names that make the file load on its own (robot.yaml's ROS names)
    "franka_ros2": {
        "translational_stiffness",
        "rotational_stiffness",
        "nullspace_stiffness",
        "robot_type",
        "arm_prefix",
    },
    "crisp": {
        *(f"task.{k}_{b}_{a}" for k in ("k", "d") for b in ("pos", "rot") for a in "xyz"),
        "nullspace.stiffness",
        "nullspace.damping",
        "nullspace.projector_type",
        "joints",
        "end_effector_frame",
        "use_local_jacobian",
    },
    "cartesian_impedance_controller": {
        *(f"stiffness.{b}.{a}" for b in ("translation", "rotation") for a in "xyz"),
        "stiffness.nullspace_stiffness",
        *(f"damping.{b}.{a}" for b in ("translation", "rotation") for a in "xyz"),
        "damping.nullspace_damping",
        "joints",
        "end_effector",
    },
}


def run(argv, capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def canonical(tmp_path, robot, gains, name="g.yaml", meta=None):
    path = tmp_path / name
    save_gains(path, gains, robot, meta=meta)
    return path


def body(path) -> dict:
    """The parsed YAML of a robot-side file (comments are not part of it)."""
    return yaml.safe_load(path.read_text())


def params_of(path) -> dict:
    doc = body(path)
    (entry,) = doc.values()
    return common.flatten(entry["ros__parameters"], str(path))


def only_file(folder, name):
    """The folder holds nothing but ``name`` (no temporary files left behind)."""
    return sorted(p.name for p in folder.iterdir()) == sorted(name)


@pytest.fixture(scope="module")
def aniso(panda):
    """Per-axis stiffness, inertia-relative damping (nsi_jax's default law)."""
    return nsi_jax.Gains.diagonal(
        panda.n, translational=[200.0, 300.0, 400.0], rotational=[10.0, 12.0, 14.0]
    )


@pytest.fixture(scope="module")
def exact_gains(panda):
    """Gains every family holds exactly: isotropic, unit-mass ratio 1 (2√K)."""
    return nsi_jax.Gains.diagonal(
        panda.n,
        translational=300.0,
        rotational=15.0,
        nullspace=5.0,
        task_damping="unit_mass",
        null_damping="unit_mass",
    )


# ---------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("kind", ["diagonal", "full"])
def test_canonical_gains_canonical_exact(panda, kind):
    g = nsi_jax.Gains.default(panda)
    if kind == "full":
        K = np.diag([300.0, 200, 250, 10, 12, 14])
        K[0, 1] = K[1, 0] = 20.0
        g = dataclasses.replace(g, K_task=jnp.asarray(K, panda.dtype))
    d = gains_to_dict(g, panda)
    assert gains_to_dict(gains_from_dict(d, panda), panda) == d


@pytest.mark.parametrize("family", FAMILIES)
def test_export_import_export_exact(tmp_path, capsys, panda, aniso, family):
    src = canonical(tmp_path, panda, aniso)
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    extra = ["--clip"] if family == "cartesian_impedance_controller" else []  # ξ>1: see below
    assert run(["export", str(src), "--format", family, "-o", str(a), *extra], capsys)[0] == 0
    back = tmp_path / "back.yaml"
    assert run(["import", str(a), "--format", family, "-o", str(back)], capsys)[0] == 0
    argv = ["export", str(back), "--format", family, "-o", str(b), "--strict"]
    code, _, err = run(argv, capsys)
    assert code == 0, err
    assert body(a) == body(b)  # exact: same keys, same numbers
    assert "changes: none" in b.read_text()


@pytest.mark.parametrize("family", FAMILIES)
def test_family_gains_round_trip_through_params(panda, exact_gains, family):
    """Gains the format can hold: canonical -> params -> Gains is exact. Lost: the projector
    (kinematic in franka / Mayr) and, for franka, rotational damping: 2 sqrt(2 K) on the
    doubled stiffness is sqrt(2) x 2 sqrt(K), +41.4 %."""
    rsg, changes, _ = rf.convert(exact_gains, panda, family)
    proj = [c for c in changes if "projector" in c]
    assert (family == "crisp") == (not proj)
    rest = [c for c in changes if c not in proj]
    if family == "franka_ros2":
        assert len(rest) == 1 and rest[0].startswith("task damping") and "41.4 %" in rest[0]
    else:
        assert rest == []
    params, more, _ = rf.to_params(rsg, panda)
    assert more == []
    g2, opts = rf.from_params(params, family, panda)
    assert rf._same_gains(g2, rsg.gains) and opts == rsg.options
    kr = float(np.asarray(rsg.gains.K_task)[3, 3])
    assert kr == (30.0 if family == "franka_ros2" else 15.0)


# ---------------------------------------------------------------------------------------------
# output: plain YAML with exactly the documented keys


@pytest.mark.parametrize("family", FAMILIES)
def test_output_is_plain_yaml_with_documented_keys(tmp_path, panda, exact_gains, family):
    rsg, changes, _ = rf.convert(exact_gains, panda, family)
    path = tmp_path / "out.yaml"
    rf.write(path, rsg, panda, prior_changes=changes)
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == [rf.format_module(family).DEFAULT_CONTROLLER_NAME]
    assert list(doc[next(iter(doc))]) == ["ros__parameters"]
    assert set(params_of(path)) == DOCUMENTED[family]


def test_header_has_provenance_posture_changes_and_heldout(tmp_path, capsys, panda, aniso):
    meta = {"heldout": {"before": {"loss": 2.5}, "after": {"loss": 1.25}}}
    src = canonical(tmp_path, panda, aniso, meta=meta)
    out = tmp_path / "fr.yaml"
    code, _, err = run(["export", str(src), "--format", "franka_ros2", "-o", str(out)], capsys)
    assert code == 0
    text = out.read_text()
    head = [ln for ln in text.splitlines() if ln.startswith("#")]
    for needle in (
        f"nsi_jax {nsi_jax.__version__}",
        f"source: {src.resolve()}",
        "robot: panda",
        "format: franka_ros2",
        "conversion posture: q0",
        "before: {loss: 2.5}",
        "after: {loss: 1.25}",
        "geometric mean",
    ):
        assert any(needle in ln for ln in head), needle
    # every change is in the header and on stderr
    changes = [ln[len("#   - ") :] for ln in head if ln.startswith("#   - ")]
    warned = [ln[len("nsi-jax: warning: ") :] for ln in err.splitlines()]
    assert warned and set(warned) <= set(changes)


# ---------------------------------------------------------------------------------------------
# conversions


def test_franka_rotational_stiffness_doubled(tmp_path, capsys, panda, exact_gains):
    src = canonical(tmp_path, panda, exact_gains)
    out = tmp_path / "fr.yaml"
    assert run(["export", str(src), "--format", "franka_ros2", "-o", str(out)], capsys)[0] == 0
    p = params_of(out)
    assert p["rotational_stiffness"] == 30.0 and p["translational_stiffness"] == 300.0
    assert "2 x 15 Nm/rad = 30" in out.read_text()


def test_anisotropic_to_scalar_reports_mean_and_change(panda, aniso):
    rsg, changes, _ = rf.convert(aniso, panda, "franka_ros2")
    gm = float(np.exp(np.mean(np.log([200.0, 300.0, 400.0]))))
    assert float(np.asarray(rsg.gains.K_task)[0, 0]) == pytest.approx(gm, rel=1e-6)  # float32
    line = next(c for c in changes if c.startswith("translational stiffness not isotropic"))
    assert f"{gm:.4g}" in line and f"{100 * (400 - gm) / 400:.3g} %" not in line
    assert f"{100 * (gm - 200) / 200:.3g} %" in line  # the largest change is on x: +44.2 %


def test_inertia_damping_converted_at_q0(panda):
    """Absolute damping of crisp = nsi_jax's inertia-aware damping at q0 (library formula)."""
    g = nsi_jax.Gains.diagonal(panda.n, damping_ratio=0.8, null_damping_ratio=0.6)
    rsg, _, _ = rf.convert(g, panda, "crisp")
    M, J = posture_matrices(panda, panda.q0)
    K = np.asarray(g.K_task, np.float64)
    D_lib = damping.inertia_damping(
        jnp.asarray(K), jnp.asarray(task_inertia(J, M)), jnp.asarray(0.8)
    )
    d = np.diagonal(np.asarray(rsg.gains.D_task))
    # 1e-4: float32 Newton-Schulz square root of the library against numpy's eigh
    np.testing.assert_allclose(d, np.diagonal(np.asarray(D_lib)), rtol=1e-4)
    assert rsg.gains.task_damping == "absolute"


def test_unit_mass_to_factors_is_posture_free(panda):
    g = nsi_jax.Gains.diagonal(
        panda.n,
        damping_ratio=[0.5, 0.6, 0.7, 0.8, 0.9, 1.0],
        null_damping_ratio=0.75,
        task_damping="unit_mass",
        null_damping="unit_mass",
    )
    rsg, changes, notes = rf.convert(g, panda, "cartesian_impedance_controller")
    np.testing.assert_array_equal(np.asarray(rsg.gains.D_task), np.asarray(g.D_task))
    assert not any("posture" in c for c in changes + notes)


def test_cross_family_franka_to_crisp(tmp_path, capsys, panda):
    """franka_ros2 file -> import -> export crisp: the quaternion-error stiffness is halved
    (same small-angle stiffness) and Franka's derived rotational damping 2 sqrt(K_f) is kept
    as absolute damping; the translational damping 2 sqrt(K) is crisp's own derived value
    (d = -1)."""
    fr = _franka_file(tmp_path, GOOD)
    back = tmp_path / "back.yaml"
    assert run(["import", str(fr), "--format", "franka_ros2", "-o", str(back)], capsys)[0] == 0
    out = tmp_path / "c.yaml"
    assert run(["export", str(back), "--format", "crisp", "-o", str(out)], capsys)[0] == 0
    p = params_of(out)
    assert p["task.k_rot_x"] == 10.0 and p["task.k_pos_x"] == 200.0
    assert p["task.d_rot_x"] == common.f32(2 * np.sqrt(20.0))
    assert p["task.d_pos_x"] == -1.0  # crisp derives 2 sqrt(200): exact
    assert p["nullspace.projector_type"] == "kinematic"  # Franka's projector, which crisp has


def test_controller_name_selects_and_names(tmp_path, capsys, panda, exact_gains):
    doc = {
        "controller_manager": {"ros__parameters": {"update_rate": 1000}},
        "a": {"ros__parameters": GOOD},
        "b": {"ros__parameters": {**GOOD, "translational_stiffness": 500.0}},
    }
    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(nsi_jax.ConfigError, match="pass --controller-name"):
        rf.read(path, "franka_ros2", panda)
    rsg = rf.read(path, "franka_ros2", panda, controller_name="b")
    assert float(np.asarray(rsg.gains.K_task)[0, 0]) == 500.0
    src = canonical(tmp_path, panda, exact_gains)
    out = tmp_path / "named.yaml"
    argv = ["export", str(src), "--format", "crisp", "-o", str(out), "--controller-name", "ci"]
    assert run(argv, capsys)[0] == 0
    assert list(body(out)) == ["ci"]


def test_crisp_reads_weights_projector_and_options(tmp_path, panda):
    names = panda.joint_names
    doc = {
        "my_ci": {
            "ros__parameters": {
                "task": {
                    **{f"k_pos_{a}": 400.0 for a in "xyz"},
                    **{f"k_rot_{a}": 20.0 for a in "xyz"},
                    "d_pos_x": 30.0,
                    "error_clip": {"x": 0.05, "y": 0.05, "z": 0.05},
                },
                "nullspace": {
                    "stiffness": 10.0,
                    "damping": 2.0,
                    "projector_type": "dynamic",
                    "weights": {names[0]: {"value": 0.5}},
                },
                "max_delta_tau": 0.25,
                "joints": list(names),
                "filter": {"q": 0.3},
            }
        }
    }
    path = tmp_path / "crisp.yaml"
    path.write_text(yaml.safe_dump(doc))
    rsg = rf.read(path, "crisp", panda)
    assert rsg.controller_name == "my_ci"
    assert rsg.options == {
        "nullspace_projector": "dynamic",
        "max_delta_tau_Nm": 0.25,
        "max_position_error_m": 0.05,
    }
    D = np.asarray(rsg.gains.D_task)
    assert rsg.gains.task_damping == "absolute" and D[0, 0] == 30.0
    assert D[1, 1] == pytest.approx(2 * np.sqrt(400.0))  # -1 (default) => 2 sqrt(K)
    kn = np.diagonal(np.asarray(rsg.gains.K_null))
    assert kn[0] == 5.0 and np.all(kn[1:] == 10.0)
    out = tmp_path / "again.yaml"
    assert rf.write(out, rsg, panda, strict=True) == []
    assert body(out) == doc  # non-gain settings kept, numbers unchanged


# ---------------------------------------------------------------------------------------------
# safety: strict, clip, bounds


def test_strict_refuses_lossy_export_and_writes_nothing(tmp_path, capsys, panda, aniso):
    src = canonical(tmp_path, panda, aniso)
    out = tmp_path / "fr.yaml"
    argv = ["export", str(src), "--format", "franka_ros2", "-o", str(out), "--strict"]
    code, _, err = run(argv, capsys)
    assert code == 2 and err.count("\n") == 1
    assert "--strict: franka_ros2 cannot hold these gains exactly" in err
    assert only_file(tmp_path, ["g.yaml"])


def test_target_range_refused_then_clipped(tmp_path, capsys, panda):
    wide = dataclasses.replace(panda, gain_bounds={})  # only crisp's own range applies
    g = nsi_jax.Gains.diagonal(panda.n, translational=[6000.0, 200, 200])
    rsg, ch, _ = rf.convert(g, wide, "crisp")
    out = tmp_path / "c.yaml"
    with pytest.raises(nsi_jax.ConfigError) as e:
        rf.write(out, rsg, wide, prior_changes=ch)
    msg = str(e.value)
    assert "task.k_pos_x = 6000" in msg and "variable_max_stiffness limit 5000" in msg
    assert "--clip" in msg
    assert not out.exists()
    changes = rf.write(out, rsg, wide, clip=True, prior_changes=ch)
    assert (
        "clipped task.k_pos_x: 6000 -> 5000 (crisp task.k_pos / variable_max_stiffness range "
        "0..5000)" in changes
    )
    assert params_of(out)["task.k_pos_x"] == 5000.0
    assert "clipped task.k_pos_x" in out.read_text()


def test_robot_bounds_refused_and_clipped_on_cli(tmp_path, capsys, panda):
    g = nsi_jax.Gains.diagonal(panda.n, translational=2500.0, rotational=200.0)  # 2x = 400
    src = canonical(tmp_path, panda, g)
    out = tmp_path / "fr.yaml"
    code, _, err = run(["export", str(src), "--format", "franka_ros2", "-o", str(out)], capsys)
    assert code == 2
    # franka_ros2 declares no range: the limit 300 is the panda's robot.yaml bound, and the
    # message says so
    assert "rotational_stiffness = 400 is above the panda robot.yaml gain_bounds limit 300" in err
    assert not out.exists()
    argv = ["export", str(src), "--format", "franka_ros2", "-o", str(out), "--clip"]
    code, _, err = run(argv, capsys)
    assert code == 0 and "clipped rotational_stiffness: 400 -> 300" in err
    assert params_of(out)["rotational_stiffness"] == 300.0


def test_robot_bounds_narrower_than_target(tmp_path, panda):
    narrow = dataclasses.replace(
        panda, gain_bounds={"translational_stiffness_N_per_m": (10.0, 1000.0)}
    )
    g = nsi_jax.Gains.diagonal(panda.n, translational=1500.0)
    rsg, _, _ = rf.convert(g, narrow, "cartesian_impedance_controller")
    with pytest.raises(nsi_jax.ConfigError, match=r"translation.x = 1500 is above the panda"):
        rf.write(tmp_path / "m.yaml", rsg, narrow, clip=False)


def test_mayr_damping_factor_range(tmp_path, panda):
    """Mayr's damping factors are 0..1: nsi_jax's default (critical w.r.t. the real inertia)
    needs > 1 on the translational axes of the Panda at q0, so it is refused."""
    rsg, _, _ = rf.convert(nsi_jax.Gains.default(panda), panda, "cartesian_impedance_controller")
    with pytest.raises(nsi_jax.ConfigError, match=r"damping.translation.x = .* limit 1"):
        rf.write(tmp_path / "m.yaml", rsg, panda)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# bad inputs: each its own message


def _franka_file(tmp_path, params, name="fr.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"ci": {"ros__parameters": params}}))
    return path


GOOD = {"translational_stiffness": 200.0, "rotational_stiffness": 20.0, "nullspace_stiffness": 1.0}


def _import_error(tmp_path, capsys, path, family="franka_ros2") -> str:
    out = tmp_path / "back.yaml"
    code, _, err = run(["import", str(path), "--format", family, "-o", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("nsi-jax: error: ")
    assert not out.exists()
    return err


def test_bad_malformed_yaml(tmp_path, capsys):
    path = tmp_path / "fr.yaml"
    path.write_text("ci:\n  ros__parameters: {translational_stiffness: [1, \n")
    assert "not valid YAML" in _import_error(tmp_path, capsys, path)


def test_bad_canonical_malformed_yaml(tmp_path, capsys):
    path = tmp_path / "g.yaml"
    path.write_text("nsi_jax_gains: 1\nrobot: [panda\n")
    out = tmp_path / "x.yaml"
    code, _, err = run(["export", str(path), "--format", "crisp", "-o", str(out)], capsys)
    assert code == 2 and "not valid YAML" in err and not out.exists()


def test_bad_format_version(tmp_path, capsys, panda):
    data = gains_to_dict(nsi_jax.Gains.default(panda), panda)
    data["nsi_jax_gains"] = 2
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "x.yaml"
    code, _, err = run(["export", str(path), "--format", "crisp", "-o", str(out)], capsys)
    assert code == 2 and "unsupported format version 2" in err and not out.exists()


def test_bad_unknown_key(tmp_path, capsys):
    path = _franka_file(tmp_path, {**GOOD, "translational_stifness": 3.0})
    assert "unknown parameter 'translational_stifness'" in _import_error(tmp_path, capsys, path)


def test_bad_missing_key(tmp_path, capsys):
    path = _franka_file(tmp_path, {k: v for k, v in GOOD.items() if k != "rotational_stiffness"})
    err = _import_error(tmp_path, capsys, path)
    assert "required parameter 'rotational_stiffness' missing" in err


def test_bad_shape(tmp_path, capsys):
    path = _franka_file(tmp_path, {**GOOD, "translational_stiffness": [200.0, 300.0]})
    assert "'translational_stiffness' must be a number" in _import_error(tmp_path, capsys, path)


def test_bad_canonical_shape(tmp_path, capsys, panda):
    data = gains_to_dict(nsi_jax.Gains.default(panda), panda)
    data["nullspace"]["stiffness_Nm_per_rad"] = [1.0] * 5
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    code, _, err = run(
        ["export", str(path), "--format", "crisp", "-o", str(tmp_path / "x")], capsys
    )
    assert code == 2 and "nullspace.stiffness_Nm_per_rad" in err and "got shape [5]" in err


def test_bad_non_finite(tmp_path, capsys):
    path = tmp_path / "fr.yaml"
    path.write_text(
        "ci:\n  ros__parameters:\n    translational_stiffness: .nan\n"
        "    rotational_stiffness: 20.0\n    nullspace_stiffness: 1.0\n"
    )
    assert "'translational_stiffness' must be finite" in _import_error(tmp_path, capsys, path)


def test_bad_negative(tmp_path, capsys):
    doc = {
        "ci": {
            "ros__parameters": {
                "task": {
                    **{f"k_pos_{a}": 400.0 for a in "xyz"},
                    **{f"k_rot_{a}": 20.0 for a in "xyz"},
                },
                "nullspace": {"stiffness": -1.0},
            }
        }
    }
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(doc))
    err = _import_error(tmp_path, capsys, path, family="crisp")
    assert "'nullspace.stiffness' = -1.0 is outside the bounds [0, 500]" in err


def test_bad_non_spd(tmp_path, capsys, panda):
    data = gains_to_dict(nsi_jax.Gains.default(panda), panda)
    data["task"]["stiffness"] = (
        np.eye(6) * 100 + 200 * np.eye(6, k=1) + 200 * np.eye(6, k=-1)
    ).tolist()
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    code, _, err = run(
        ["export", str(path), "--format", "crisp", "-o", str(tmp_path / "x")], capsys
    )
    assert code == 2 and "task.stiffness: matrix must be positive definite" in err


def test_bad_wrong_robot_in_canonical_file(tmp_path, capsys, panda):
    data = gains_to_dict(nsi_jax.Gains.default(panda), panda)
    data["robot"] = "iiwa14"
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    argv = ["export", str(path), "--robot", "panda", "--format", "crisp", "-o", str(tmp_path / "x")]
    code, _, err = run(argv, capsys)
    assert code == 2 and "the gains are for 'iiwa14', not for 'panda'" in err


def test_bad_wrong_robot_for_format(tmp_path):
    arm6 = get_robot("arm6")
    rsg, _, _ = rf.convert(nsi_jax.Gains.default(arm6), arm6, "crisp")
    with pytest.raises(nsi_jax.ConfigError, match="runs on Franka arms"):
        rf.convert(nsi_jax.Gains.default(arm6), arm6, "franka_ros2")
    with pytest.raises(nsi_jax.ConfigError, match="not on robot 'arm6'"):
        rf.write(tmp_path / "x.yaml", dataclasses.replace(rsg, family="franka_ros2"), arm6)


def test_bad_wrong_robot_for_file(tmp_path, capsys):
    doc = {
        "ci": {
            "ros__parameters": {
                "task": {
                    **{f"k_pos_{a}": 400.0 for a in "xyz"},
                    **{f"k_rot_{a}": 20.0 for a in "xyz"},
                },
                "nullspace": {"stiffness": 1.0, "weights": {"fr3_joint1": {"value": 0.5}}},
            }
        }
    }
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(doc))
    err = _import_error(tmp_path, capsys, path, family="crisp")
    assert "'fr3_joint1' is not one of the joints" in err and "robot 'panda'" in err


def test_read_without_robot(tmp_path):
    """franka_ros2 files are for 7-joint arms; crisp / Mayr files need their 'joints'."""
    rsg = rf.read(_franka_file(tmp_path, GOOD), "franka_ros2")
    assert np.asarray(rsg.gains.K_null).shape == (7, 7)
    assert float(np.asarray(rsg.gains.K_task)[3, 3]) == 20.0
    params = {"stiffness": {"translation": {a: 100.0 for a in "xyz"}}}
    params["stiffness"]["rotation"] = {a: 10.0 for a in "xyz"}
    params["stiffness"]["nullspace_stiffness"] = 2.0
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"m": {"ros__parameters": params}}))
    with pytest.raises(nsi_jax.ConfigError, match="does not list its 'joints'"):
        rf.read(path, "cartesian_impedance_controller")
    params["joints"] = ["a", "b", "c", "d", "e", "f"]
    path.write_text(yaml.safe_dump({"m": {"ros__parameters": params}}))
    rsg = rf.read(path, "cartesian_impedance_controller")
    assert np.asarray(rsg.gains.K_null).shape == (6, 6)


def test_provenance_line_is_the_canonical_meta(tmp_path, capsys, panda, exact_gains):
    meta = {"seed": 3, "spec": {"timing": {"duration_s": 1.0}}, "heldout": {"after": {"l": 1.0}}}
    src = canonical(tmp_path, panda, exact_gains, meta=meta)
    out = tmp_path / "c.yaml"
    assert run(["export", str(src), "--format", "crisp", "-o", str(out)], capsys)[0] == 0
    (line,) = [ln for ln in out.read_text().splitlines() if ln.startswith("# nsi_jax_prov")]
    assert json.loads(line[len("# nsi_jax_provenance: ") :]) == meta


def test_bad_unwritable_destination(tmp_path, capsys, panda, exact_gains):
    src = canonical(tmp_path, panda, exact_gains)
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "fr.yaml"  # parent is a file
    code, _, err = run(["export", str(src), "--format", "crisp", "-o", str(out)], capsys)
    assert code == 2 and "does not exist; create it first" in err


def test_bad_permission_denied(tmp_path, monkeypatch, panda, exact_gains):
    import tempfile

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    rsg, _, _ = rf.convert(exact_gains, panda, "crisp")
    with pytest.raises(nsi_jax.ConfigError, match="cannot write .*Permission denied"):
        rf.write(tmp_path / "c.yaml", rsg, panda)
    assert list(tmp_path.iterdir()) == []


def test_bad_existing_destination_without_force(tmp_path, capsys, panda, exact_gains):
    src = canonical(tmp_path, panda, exact_gains)
    out = tmp_path / "c.yaml"
    out.write_text("keep me\n")
    code, _, err = run(["export", str(src), "--format", "crisp", "-o", str(out)], capsys)
    assert code == 2 and "exists; choose another path or pass --force" in err
    assert out.read_text() == "keep me\n"
    code, _, _ = run(["export", str(src), "--format", "crisp", "-o", str(out), "--force"], capsys)
    assert code == 0 and "k_pos_x" in out.read_text()


@pytest.mark.parametrize("force", [False, True])
@pytest.mark.parametrize("where", ["fsync", "rename"])
def test_failure_during_write_leaves_nothing(
    tmp_path, monkeypatch, panda, exact_gains, force, where
):
    rsg, _, _ = rf.convert(exact_gains, panda, "franka_ros2")
    out = tmp_path / "fr.yaml"
    if force:
        out.write_text("old\n")

    def boom(*a, **k):
        raise OSError(5, "Input/output error (injected)")

    if where == "fsync":
        monkeypatch.setattr(os, "fsync", boom)
    else:
        monkeypatch.setattr(os, "replace", boom)
        monkeypatch.setattr(os, "link", boom)  # (without force a failed link falls back)
    with pytest.raises(nsi_jax.ConfigError, match="cannot write .*injected"):
        rf.write(out, rsg, panda, force=force)
    assert only_file(tmp_path, ["fr.yaml"] if force else [])  # no temporary file either
    if force:
        assert out.read_text() == "old\n"  # the old file untouched


def test_help_imports_no_jax():
    code = (
        "import sys\nfrom nsi_jax import cli\n"
        "try:\n    cli.main(['export', '--help'])\nexcept SystemExit:\n    pass\n"
        "assert 'jax' not in sys.modules and 'numpy' not in sys.modules, 'imported'\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert "--strict" in r.stdout and "--clip" in r.stdout


def test_crisp_dynamic_projector_regularization_key(panda):
    """With crisp's dynamic projector, λ is crisp's operational_space_regularization (its
    nullspace.regularization, bounded to [1e-6, 1e-4], belongs to the kinematic projector):
    a crisp-family gain set converted back to crisp keeps λ under the right key."""
    gains, _ = nsi_jax.files.families.family_default_gains("crisp", panda)
    options = {"nullspace_projector": "dynamic", "pinv_damping": 0.01}
    rsg, _, _ = rf.convert(gains, panda, "crisp", source_family="crisp", source_options=options)
    params = rsg.extra["params"]
    assert params["nullspace.projector_type"] == "dynamic"
    assert params["operational_space_regularization"] == pytest.approx(0.01)
    assert "nullspace.regularization" not in params
    kin = {"nullspace_projector": "kinematic", "pinv_damping": 1e-5}
    rsg, _, _ = rf.convert(gains, panda, "crisp", source_family="crisp", source_options=kin)
    assert rsg.extra["params"]["nullspace.regularization"] == pytest.approx(1e-5)
    assert "operational_space_regularization" not in rsg.extra["params"]


def test_the_provenance_line_reads_back_what_export_writes():
    """``export`` writes the provenance with provenance_line under the header's "# "; check
    reads it with read_provenance: the same mapping (JSON types), {} without the line, and a
    damaged line is a ConfigError naming it, not a silent {}."""
    from nsi_jax.errors import ConfigError
    from nsi_jax.robot_formats.provenance import provenance_line, read_provenance

    meta = {"tool": "nsi-jax tune", "seed": 3, "heldout": {"after": {"peak_pos_mm": 1.5}}}
    text = f"# header\n# {provenance_line(meta)}\nctrl:\n  ros__parameters: {{}}\n"
    assert read_provenance(text) == meta
    assert read_provenance("# header\nctrl: {}\n") == {}
    with pytest.raises(ConfigError, match="provenance comment is not valid JSON"):
        read_provenance(f"# {provenance_line(meta)[:-3]}\n")
