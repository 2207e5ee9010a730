"""The ``nsi-jax`` command (info, simulate), the gains YAML and the numpy baseline law.

Every successful ``simulate`` here uses the same robot, spec (3 episodes x 0.05 s) and chunk
size, so they share ONE compiled episode batch (``nsi_jax.cli`` caches the robot per name and
``engine.compiled_batch`` is cached per robot/spec). Bad input must fail before any compile.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import yaml
from conftest import ROOT

import nsi_jax
from nsi_jax import cli
from nsi_jax.benchmarks import numpy_law
from nsi_jax.cli import bench, caches, options
from nsi_jax.files.gains_io import gains_to_dict, load_gains, save_gains
from nsi_jax.runtime import _timings, cache
from nsi_jax.simulation.episodes import default_push_bodies

EPISODES = 3
SIM = ["simulate", "--episodes", str(EPISODES), "--duration", "0.05", "--chunk-size", "2"]
SIM += ["--no-progress"]
OUTPUTS = ("metrics.json", "episodes.csv", "envelope.png", "by_body.png")


@pytest.fixture(autouse=True)
def _test_cache(monkeypatch):
    """The CLI's compilation cache = the test suite's (never the user's ~/.cache)."""
    monkeypatch.setenv(
        cache.CACHE_ENV, os.environ.get("NSI_JAX_TEST_CACHE", str(ROOT / ".jax_cache"))
    )


def run(argv, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``nsi-jax argv`` in this process."""
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_info_runs(capsys):
    code, out, _ = run(["info"], capsys)
    assert code == 0
    assert "XLA flag" in out and "panda" in out


def test_simulate_outputs_and_no_clobber(tmp_path, capsys):
    out_dir = tmp_path / "run"
    code, out, _ = run([*SIM, "--out", str(out_dir)], capsys)
    assert code == 0
    assert "position error, RMS" in out and f"episodes {EPISODES}" in out
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(OUTPUTS)  # no temp files left

    doc = json.loads((out_dir / "metrics.json").read_text())
    agg, meta = doc["aggregate"], doc["meta"]
    assert agg["episodes"] == EPISODES and meta["episodes"] == EPISODES
    assert meta["robot"] == "panda" and meta["seed"] == 0
    assert meta["spec"]["timing"]["duration_s"] == 0.05
    assert meta["gains"]["task"]["damping_mode"] == "inertia"
    assert {"jax", "mujoco", "nsi_jax"} <= set(meta["versions"])
    assert meta["wall_times_s"]["total"] > 0
    for key, st in agg["metrics"].items():
        for stat in ("mean", "p95", "max"):
            assert st[stat] is not None and math.isfinite(st[stat]), (key, stat)
    # holding the start pose for 50 ms (pushes start later): tiny errors, no divergence
    assert agg["diverged"] == 0 and agg["metrics"]["peak_pos_m"]["max"] < 1.0  # [mm]

    with open(out_dir / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == EPISODES
    assert [int(r["episode"]) for r in rows] == list(range(EPISODES))
    for r in rows:
        assert r["push_bodies"] in default_push_bodies(options.load_robot("panda"))
        assert 10.0 <= float(r["push_force_N"]) <= 40.0  # default force range [N]
        for k in ("rms_pos_m", "peak_pos_m", "peak_tau_worst_Nm", "payload_kg"):
            assert math.isfinite(float(r[k])), k
        assert r["diverged"] == "0"
    for png in ("envelope.png", "by_body.png"):
        assert (out_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a second run into the non-empty folder is refused and touches nothing
    before = snapshot(out_dir)
    code, _, err = run([*SIM, "--out", str(out_dir)], capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("nsi-jax: error: --out:")
    assert "--overwrite" in err
    assert snapshot(out_dir) == before

    # --overwrite replaces our files, keeps the user's other files
    (out_dir / "notes.txt").write_text("mine")
    code, _, _ = run([*SIM, "--out", str(out_dir), "--overwrite", "--seed", "1"], capsys)
    assert code == 0
    assert (out_dir / "notes.txt").read_text() == "mine"
    assert json.loads((out_dir / "metrics.json").read_text())["meta"]["seed"] == 1


def test_simulate_timings_record(tmp_path, capsys):
    """--timings adds one JSON record to stderr (phases, jax's trace/lower/compile within them)
    and removes its jax listeners afterwards."""
    from jax._src import monitoring

    def listeners():
        return len(monitoring._event_time_span_listeners), len(monitoring._event_listeners)

    before = listeners()
    code, _, err = run([*SIM, "--timings", "--out", str(tmp_path / "t")], capsys)
    assert code == 0
    assert err.count("\n") == 1, err
    doc = _timings.parse_line(err)
    assert doc is not None, err
    phases = doc["phases_s"]
    assert set(phases) == {"import", "load_robot", "simulate", "write"}
    assert all(v >= 0 for v in phases.values()) and phases["write"] > 0
    in_sim = doc["jax_by_phase_s"]["simulate"]
    assert set(in_sim) == {"trace", "lower", "compile"}
    assert 0 <= sum(in_sim.values()) <= phases["simulate"] + 1e-3  # inside the phase
    for kind, total in doc["jax_s"].items():
        assert total + 1e-3 >= in_sim[kind]
    assert doc["total_s"] + 1e-3 >= sum(phases.values())
    assert listeners() == before


def test_simulate_with_gains_and_spec_files(tmp_path, capsys, panda):
    gains = nsi_jax.Gains.diagonal(7, translational=[300.0, 250.0, 200.0], rotational=20.0)
    save_gains(tmp_path / "g.yaml", gains, panda)
    (tmp_path / "spec.yaml").write_text("pushes:\n  count: 1\n  shape: half_sine\n")
    argv = [*SIM, "--gains", str(tmp_path / "g.yaml"), "--spec", str(tmp_path / "spec.yaml")]
    code, _, _ = run([*argv, "--out", str(tmp_path / "o")], capsys)
    assert code == 0
    meta = json.loads((tmp_path / "o" / "metrics.json").read_text())["meta"]
    assert meta["gains"]["task"]["stiffness"]["translational_N_per_m"] == [300.0, 250.0, 200.0]
    assert meta["spec_file"].endswith("spec.yaml")


@pytest.mark.parametrize(
    "extra, files, field",
    [
        (["--robot", "nosuchbot"], {}, "--robot"),
        (["--episodes", "0"], {}, "--episodes"),
        (["--duration", "0"], {}, "--duration"),
        (["--duration", "-1"], {}, "--duration"),
        (["--duration", "nan"], {}, "--duration"),
        (["--chunk-size", "0"], {}, "--chunk-size"),
        (["--episodes", "many"], {}, "--episodes"),  # argparse type error
        (
            ["--spec", "{d}/s.yaml"],
            {"s.yaml": "pushes:\n  bodies: [nosuchlink]\n"},
            "pushes.bodies",
        ),
        (["--spec", "{d}/s.yaml"], {"s.yaml": "timing: [1, 2\n"}, "not valid YAML"),
        (["--spec", "{d}/s.yaml"], {"s.yaml": "timing:\n  durration_s: 1\n"}, "durration_s"),
        (["--spec", "{d}/s.yaml"], {"s.yaml": "pushes:\n  count: many\n"}, "pushes.count"),
        (["--spec", "{d}/missing.yaml"], {}, "--spec"),
        (["--gains", "{d}/missing.yaml"], {}, "--gains"),
        (["--gains", "{d}/g.yaml"], {"g.yaml": "nsi_jax_gains: [1\n"}, "not valid YAML"),
        (["--gains", "{d}/g.yaml"], {"g.yaml": "robot: panda\ncolour: red\n"}, "colour"),
    ],
)
def test_simulate_bad_input_exits_2_with_one_line(tmp_path, capsys, extra, files, field):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    out_dir = tmp_path / "out"
    argv = [*SIM, "--out", str(out_dir), *(a.replace("{d}", str(tmp_path)) for a in extra)]
    code, _, err = run(argv, capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("nsi-jax: error:"), err
    assert field in err, err
    assert not out_dir.exists()  # failed before creating anything


def test_simulate_bad_gains_file_names_field(tmp_path, capsys, panda):
    data = gains_to_dict(nsi_jax.Gains.default(panda), panda)
    data["nullspace"]["stiffness_Nm_per_rad"] = [10.0] * 6
    (tmp_path / "g.yaml").write_text(yaml.safe_dump(data))
    code, _, err = run(
        [*SIM, "--out", str(tmp_path / "o"), "--gains", str(tmp_path / "g.yaml")], capsys
    )
    assert code == 2 and err.count("\n") == 1
    assert "nullspace.stiffness_Nm_per_rad" in err and "7" in err


def test_missing_out_is_an_argparse_error(capsys):
    code, _, err = run(SIM, capsys)
    assert code == 2 and err.count("\n") == 1 and "--out" in err


def test_cache_dir_env_and_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "c"))
    assert caches.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv(cache.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert caches.default_cache_dir() == tmp_path / "x" / "nsi_jax"


def test_sim_benchmark_registered():
    assert bench.BENCHMARKS["sim"] == "nsi_jax.benchmarks.sim"


# ---------------------------------------------------------------------------------------------
# gains YAML


def _assert_same_gains(a: nsi_jax.Gains, b: nsi_jax.Gains) -> None:
    assert (a.task_damping, a.null_damping) == (b.task_damping, b.null_damping)
    for f in ("K_task", "D_task", "K_null", "D_null"):
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.dtype == y.dtype and np.array_equal(x, y), f  # exact round trip


def _coupled(panda) -> nsi_jax.Gains:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    K = A @ A.T + 6 * np.eye(6)
    B = rng.standard_normal((7, 7))
    return nsi_jax.Gains(
        K_task=jnp.asarray(100.0 * K, panda.dtype),
        D_task=jnp.asarray(np.diag(np.arange(1.0, 7.0)) * 10.0, panda.dtype),
        K_null=jnp.asarray(B @ B.T, panda.dtype),
        D_null=jnp.asarray(B @ B.T + np.eye(7), panda.dtype),
        task_damping="absolute",
        null_damping="absolute",
    )


@pytest.mark.parametrize("kind", ["default", "unit_mass", "absolute_diag", "coupled"])
def test_gains_yaml_round_trip(tmp_path, panda, kind):
    gains = {
        "default": lambda: nsi_jax.Gains.default(panda),
        "unit_mass": lambda: nsi_jax.Gains.diagonal(
            7, [100.0, 200.1, 0.3], 7.7, [0.0, 1, 2, 3, 4, 5, 6], 0.7, 0.1, "unit_mass", "unit_mass"
        ),
        "absolute_diag": lambda: nsi_jax.Gains.diagonal(
            7,
            damping_ratio=[30.0] * 6,
            null_damping_ratio=[1.5] * 7,
            task_damping="absolute",
            null_damping="absolute",
        ),
        "coupled": lambda: _coupled(panda),
    }[kind]()
    path = save_gains(tmp_path / "gains.yaml", gains, panda)
    _assert_same_gains(gains, load_gains(path, panda))
    data = yaml.safe_load(path.read_text())
    assert data["nsi_jax_gains"] == 1 and data["robot"] == "panda"
    assert [p.name for p in tmp_path.iterdir()] == ["gains.yaml"]  # no temp file left


def test_save_gains_refuses_overwrite(tmp_path, panda):
    path = tmp_path / "g.yaml"
    save_gains(path, nsi_jax.Gains.default(panda), panda)
    before = path.read_bytes()
    with pytest.raises(nsi_jax.ConfigError, match="overwrite=True"):
        save_gains(path, nsi_jax.Gains.diagonal(7, 300.0), panda)
    assert path.read_bytes() == before
    save_gains(path, nsi_jax.Gains.diagonal(7, 300.0), panda, overwrite=True)
    assert float(load_gains(path, panda).K_task[0, 0]) == 300.0


def _edit(data: dict, dotted: str, value) -> dict:
    *parents, last = dotted.split(".")
    node = data
    for k in parents:
        node = node[k]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return data


@pytest.mark.parametrize(
    "dotted, value, field",
    [
        ("colour", "red", "colour"),
        ("task.stifness", 1.0, "stifness"),
        ("robot", "iiwa14", "robot"),
        ("nsi_jax_gains", 2, "nsi_jax_gains"),
        ("nsi_jax_gains", KeyError, "nsi_jax_gains"),
        ("task.stiffness.translational_N_per_m", [200.0, 200.0], "translational_N_per_m"),
        ("task.stiffness.rotational_Nm_per_rad", [10.0, -1.0, 10.0], "rotational_Nm_per_rad"),
        ("task.stiffness.rotational_Nm_per_rad", [10.0, float("nan"), 10.0], "rotational"),
        ("task.stiffness", [[1.0, 2.0], [2.0, 1.0]], "task.stiffness"),
        ("task.stiffness", (np.eye(6) - 2 * np.diag([0, 0, 0, 0, 0, 1.0])).tolist(), "task.stiff"),
        (
            "task.stiffness",
            (np.eye(6) + 2 * np.eye(6, k=1) + 2 * np.eye(6, k=-1)).tolist(),
            "task.stiffness: matrix must be positive definite",
        ),
        ("task.stiffness", (np.eye(6) + 0.5 * np.eye(6, k=1)).tolist(), "symmetric"),
        ("task.damping_mode", "critical", "task.damping_mode"),
        ("task.damping", [1.0] * 5, "task.damping"),
        ("task.damping", [1.0, 1, 1, 1, 1, 0], "task.damping"),
        ("nullspace.stiffness_Nm_per_rad", [10.0] * 8, "nullspace.stiffness_Nm_per_rad"),
        ("nullspace.stiffness_Nm_per_rad", ["ten"] * 7, "nullspace.stiffness_Nm_per_rad"),
        ("nullspace.damping", [-1.0] * 7, "nullspace.damping"),
        ("nullspace.damping", float("inf"), "nullspace.damping"),
    ],
)
def test_load_gains_errors_name_the_field(tmp_path, panda, dotted, value, field):
    data = _edit(gains_to_dict(nsi_jax.Gains.default(panda), panda), dotted, value)
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(nsi_jax.ConfigError) as e:
        load_gains(path, panda)
    assert str(path) in str(e.value) and field in str(e.value), str(e.value)


def test_load_gains_not_a_mapping(tmp_path, panda):
    path = tmp_path / "g.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(nsi_jax.ConfigError, match="top level"):
        load_gains(path, panda)


# ---------------------------------------------------------------------------------------------
# the numpy baseline computes the same law


def test_numpy_law_equals_nsi_jax_torque():
    """float64: ‖τ_numpy − τ_jax‖ ≤ 1e-8 ‖τ_jax‖ at random states, targets and null postures,
    for inertia-aware and unit-mass damping. projector_eps=0 on the JAX side: the exact
    projector, which the numpy Khatib projector computes (the default ε = 1e-10 changes τ by a
    few 1e-9 relative at these postures, up to ε/ρ ≈ 4e-8 on the null-space term)."""
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        robot = nsi_jax.load_robot("panda").astype("float64")
        exact = nsi_jax.ControllerConfig(projector_eps=0.0)
        for mode in ("inertia", "unit_mass"):  # one compile each
            gains = nsi_jax.Gains.diagonal(
                robot.n,
                translational=[300.0, 200.0, 150.0],
                rotational=[20.0, 10.0, 15.0],
                nullspace=np.linspace(5.0, 15.0, robot.n),
                damping_ratio=[0.7, 0.8, 0.9, 1.0, 1.1, 1.2],
                null_damping_ratio=0.9,
                task_damping=mode,
                null_damping=mode,
                dtype="float64",
            )
            q = robot.q0 + 0.3 * rng.standard_normal((4, robot.n))
            qdot = 0.5 * rng.standard_normal((4, robot.n))
            q_null = robot.q0 + 0.2 * rng.standard_normal((4, robot.n))

            def tau_jax(q, qdot, q_null, gains=gains):
                target = nsi_jax.Target.hold(robot, q_null)
                data = nsi_jax.make_state(robot, q, qdot)
                return nsi_jax.torque(robot, data, gains, target, exact)

            taus = np.asarray(jax.jit(jax.vmap(tau_jax))(q, qdot, q_null))
            d = mujoco.MjData(robot.mj_model)
            for i in range(len(q)):
                p_d, R_d = numpy_law.hold_target(robot, q_null[i])
                law = numpy_law.NumpyLaw(robot, gains, p_d, R_d, q_null[i], exact)
                d.qpos[:], d.qvel[:] = q[i], qdot[i]
                mujoco.mj_forward(robot.mj_model, d)
                tau_np = law.torque(d)
                err = np.linalg.norm(tau_np - taus[i]) / np.linalg.norm(taus[i])
                assert err <= 1e-8, (mode, i, err)
