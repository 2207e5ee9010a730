"""``identify``: the fit recovers hidden plant parameters from a short synthetic log made by the
episode engine, says which it cannot identify, writes a spec that ``simulate``/``tune --spec``
load, and writes nothing for a bad log.

Small on purpose (the suite's time budget): the 6-joint fixture arm, a 1.2 s log, windows of
20 steps, two free groups (payload mass and friction), one compiled fit program shared by
every test through the module's fixtures. The 20 s recovery figures of Panda and iiwa14 come
from ``tuning/identify_recovery.py``, not from here.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from conftest import get_robot

from nsi_jax.errors import LogError
from nsi_jax.identify import fit
from nsi_jax.identify.log import RobotLog, write_csv
from nsi_jax.identify.synthetic import Truth, make_log
from nsi_jax.identify.unknowns import Unknowns
from nsi_jax.simulation.episodes import EpisodeSpec
from tuning.objective import DEFAULT_SPEC

FREE = ("payload_mass", "friction")
OPTIONS = fit.FitOptions(window_steps=20, max_windows=48, chunk=16, max_iterations=8)


@pytest.fixture(scope="module")
def robot():
    return get_robot("arm6")


@pytest.fixture(scope="module")
def truth(robot):
    n = robot.n
    return Truth(
        payload_mass_kg=0.8,
        payload_com_m=(0.0, 0.0, 0.0),
        friction_Nm=(0.4,) * n,
        damping_scale=(1.0,) * n,
        offset_Nm=(0.0,) * n,
        delay_steps=1,
    )


# the tuning scenario without its sensor noise: a log of 1.2 s singles out the delay only
# without it (test_noisy_short_log_keeps_the_true_delay_plausible has the noise)
NOISELESS = DEFAULT_SPEC.replace(
    sensing=dataclasses.replace(DEFAULT_SPEC.sensing, q_noise_rad=0.0, qdot_noise_rad_s=0.0)
)


@pytest.fixture(scope="module")
def log(robot, truth):
    return make_log(robot, truth, NOISELESS, duration_s=1.2, seed=3)


@pytest.fixture(scope="module")
def run(robot, log, tmp_path_factory):
    """``nsi-jax identify`` on the log's CSV: (output folder, identify.json, printed text)."""
    import contextlib
    import io
    import json

    from tuning.cli import main

    tmp = tmp_path_factory.mktemp("identify")
    csv = write_csv(log, tmp / "log.csv")
    out = tmp / "id"
    argv = ["identify", str(csv), "--robot", robot_path(), "--out", str(out)]
    argv += ["--free", ",".join(FREE), "--window-steps", str(OPTIONS.window_steps)]
    argv += ["--max-windows", str(OPTIONS.max_windows), "--chunk", str(OPTIONS.chunk)]
    argv += ["--max-iterations", str(OPTIONS.max_iterations)]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(argv) == 0
    return out, json.loads((out / "identify.json").read_text()), printed.getvalue()


def test_log_is_what_the_engine_applied(robot, log):
    # a robot that adds the gravity logs the command without it: at rest at the start the
    # controller commands only what holds the payload the nominal model lacks, i.e. far less
    # than gravity itself (the arm's gravity torque is tens of Nm)
    assert log.tau_Nm.shape == (1200, robot.n)
    assert np.all(np.isfinite(log.tau_Nm))
    assert np.max(np.abs(log.tau_Nm[:5])) < 10.0
    np.testing.assert_allclose(np.diff(log.t_s), 1e-3, rtol=1e-9)


def test_recovers_payload_friction_and_delay(robot, log, truth, run):
    # tolerances of the issue: mass within 5 % (or 0.05 kg), friction within 0.1 Nm on the
    # joints that moved, the delay exact
    _, result, printed = run
    p = result["parameters"]
    assert result["delay_steps"] == truth.delay_steps
    assert p["payload_mass_kg"]["status"] == "identified"
    assert abs(p["payload_mass_kg"]["value"] - truth.payload_mass_kg) < 0.05
    moved = _moved(log)
    assert moved.sum() >= 2
    for j in np.flatnonzero(moved):
        e = p[f"friction_{j + 1}_Nm"]
        assert e["status"] == "identified", j
        assert abs(e["value"] - truth.friction_Nm[j]) < 0.1, j
    # frozen groups stay at their prior mean and are not printed
    assert p["damping_1_scale"] == {**p["damping_1_scale"], "status": "frozen", "value": 1.0}
    assert "damping_1_scale" not in printed and "payload_mass_kg" in printed
    # the residual is at the sensor noise (5e-3 rad/s), far below the prior's
    res = result["residuals"]
    assert (
        res["rms_qdot_rad_s"] < 1e-2 and 3 * res["rms_qdot_rad_s"] < res["rms_qdot_at_prior_rad_s"]
    )


def test_noisy_short_log_keeps_the_true_delay_plausible(robot):
    # With the sensor noise, a 1.2 s log cannot single out the delay, but the true one must be
    # among those reported plausible, and the spec then draws from their range. Starting each
    # window at its logged sample (start offsets pinned, start_prior 1e-3) instead reports
    # delay 0 alone here (truth 2, seed 3: checked when this test was written): the noise the
    # controller damped in that sample is replayed against the noise itself.
    n = robot.n
    truth = Truth(0.8, (0.0, 0.0, 0.0), (0.4,) * n, (1.0,) * n, (0.0,) * n, delay_steps=2)
    noisy = make_log(robot, truth, DEFAULT_SPEC, duration_s=1.2, seed=3)
    result = fit.identify(robot, noisy, Unknowns(free=FREE, delay_steps=(0, 2)), OPTIONS)
    assert truth.delay_steps in result.delay_plausible
    assert result.delay_steps in result.delay_plausible
    assert result.delay_status == (
        "identified" if len(result.delay_plausible) == 1 else "not identifiable"
    )
    # the payload is still found (5 % of 0.8 kg)
    assert abs(result.value("payload_mass_kg") - truth.payload_mass_kg) < 0.04


def test_uncertainty_is_finite_on_a_noiseless_or_singular_problem():
    # zero residuals (a noiseless log) and a parameter the data does not touch (a zero column)
    H = np.diag([4.0, 0.0])
    G = np.zeros((3, 2))
    std, curv, s = fit._uncertainty(H, G, 0.0, 100)
    assert np.all(np.isfinite(std)) and np.all(np.isfinite(curv)) and np.isfinite(s)
    assert curv[1] == pytest.approx(1.0)  # the prior's: not identifiable
    assert curv[0] < 1e-5


def test_too_short_log_is_refused(robot, log):
    short = RobotLog(log.t_s[:60], log.q_rad[:60], log.qdot_rad_s[:60], log.tau_Nm[:60])
    with pytest.raises(LogError, match="too short.*record at least"):
        fit.identify(robot, short, Unknowns(free=FREE), OPTIONS)


def test_command_writes_a_spec_that_simulate_and_tune_load(robot, run):
    from nsi_jax.cli import options

    out, result, _ = run
    assert sorted(p.name for p in out.iterdir()) == ["fit.png", "identified.yaml", "identify.json"]
    # simulate and tune read --spec through options.load_spec_arg
    args = argparse.Namespace(spec=str(out / "identified.yaml"), duration=None)
    spec = options.load_spec_arg(args, robot, DEFAULT_SPEC)
    assert spec == EpisodeSpec.from_yaml(out / "identified.yaml")
    mass = result["parameters"]["payload_mass_kg"]
    lo, hi = spec.randomization.payload_mass_kg
    assert lo == pytest.approx(mass["value"] - mass["std"])
    assert hi == pytest.approx(mass["value"] + mass["std"])
    plausible = result["delay_plausible"]
    assert result["delay_steps"] in plausible
    assert spec.sensing.delay_steps == (min(plausible), max(plausible))
    # what was not fitted is the tuning scenario's
    assert spec.randomization.joint_damping_scale == DEFAULT_SPEC.randomization.joint_damping_scale
    rest = dict(randomization=DEFAULT_SPEC.randomization, sensing=DEFAULT_SPEC.sensing)
    assert dataclasses.replace(spec, **rest) == DEFAULT_SPEC
    assert dataclasses.replace(spec.sensing, delay_steps=(0, 2)) == DEFAULT_SPEC.sensing


def test_command_writes_nothing_for_a_bad_log(robot, tmp_path, capsys):
    from tuning.cli import main

    bad = tmp_path / "bad.csv"
    bad.write_text("t,q_1\n0,0\n")
    out = tmp_path / "id"
    assert main(["identify", str(bad), "--robot", str(robot_path()), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "missing column" in err and "dq_1" in err
    assert not out.exists()


def _moved(log: RobotLog) -> np.ndarray:
    """Joints whose speed exceeded 0.1 rad/s somewhere in the log."""
    return np.max(np.abs(log.qdot_rad_s), axis=0) > 0.1


def robot_path():
    from conftest import robot_source

    return robot_source("arm6")


@pytest.mark.parametrize("flag, enabled", [([], True), (["--no-cache"], False)])
def test_command_turns_the_caches_on_before_it_compiles(tmp_path, monkeypatch, flag, enabled):
    """identify keeps its compiled programs like tune and check (a short log is mostly
    compile), and --no-cache turns them off; the call comes before the log is read, so a
    sentinel raised there stops the command before any program exists."""
    from nsi_jax.cli import caches
    from tuning.cli import main

    class Called(Exception):
        pass

    def setup(on=True):
        raise Called(on)

    monkeypatch.setattr(caches, "setup_compilation_cache", setup)
    log = tmp_path / "log.csv"
    log.write_text("t,q_1\n0,0\n")
    argv = ["identify", str(log), "--robot", str(robot_path()), "--out", str(tmp_path / "id")]
    with pytest.raises(Called) as called:
        main([*argv, *flag])
    assert called.value.args == (enabled,)
    assert not (tmp_path / "id").exists()


def test_windows_split_evenly_over_the_fewest_calls():
    """fit.chunk_size: as few compiled calls as ``chunk`` allows, each no larger than it, and
    less than one padded (wasted) window per call (64 windows a call padded 23 to 64)."""
    for windows in range(1, 300):
        for chunk in (1, 7, 16, 64):
            B = fit.chunk_size(windows, chunk)
            calls = -(-windows // B)
            assert 1 <= B <= chunk
            assert calls == -(-windows // chunk)
            assert calls * B - windows < calls


def test_joints_the_log_does_not_excite_keep_the_scenarios_range():
    """identified.yaml has one damping range for all joints: with joint 1's damping identified
    (0.4 ± 0.3) and joint 2's not, the range spans joint 1's interval AND the base spec's
    (1, 1) -- joint 2 keeps the scenario's guess instead of being drawn from [0.1, 0.7]; with
    both identified, their intervals alone; friction likewise; a frozen group keeps the base."""
    from nsi_jax.identify.outputs import identified_spec
    from nsi_jax.identify.unknowns import layout

    n = 2
    lay = layout(Unknowns(), n)
    x, std = lay.mean.copy(), np.zeros(lay.size)
    status = ["frozen"] * lay.size
    for name, value, sd, st in (
        ("damping_1_scale", 0.4, 0.3, "identified"),
        ("damping_2_scale", 1.0, 0.0, "not identifiable"),
        ("friction_1_Nm", 0.5, 0.1, "identified"),
        ("friction_2_Nm", 0.3, 0.05, "identified"),
    ):
        i = lay.names.index(name)
        x[i], std[i], status[i] = value, sd, st
    base = DEFAULT_SPEC.replace(
        randomization=dataclasses.replace(DEFAULT_SPEC.randomization, joint_damping_scale=(1, 1))
    )

    def result(status):
        return fit.Identification(
            lay, x, std, tuple(status), 0, (0,), {0: 0.0}, np.zeros(1, int), np.zeros((1, 4)),
            np.ones(1, bool), 0.0, 0.0, 0.0, 1.0, 1, 50, 1e-3,
        )  # fmt: skip

    r = identified_spec(result(status), base, n).randomization
    assert r.joint_damping_scale == pytest.approx((0.1, 1.0))
    assert r.joint_friction_Nm == pytest.approx((0.25, 0.6))
    assert r.payload_mass_kg == base.randomization.payload_mass_kg  # frozen
    status[lay.names.index("damping_2_scale")] = "identified"
    r = identified_spec(result(status), base, n).randomization
    assert r.joint_damping_scale == pytest.approx((0.1, 1.0))  # joint 2 at 1.0 ± 0
    x[lay.names.index("damping_2_scale")] = 0.6
    r = identified_spec(result(status), base, n).randomization
    assert r.joint_damping_scale == pytest.approx((0.1, 0.7))
