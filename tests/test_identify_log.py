"""Robot logs: CSV round trip and the bad-log errors (each names the column and the fix)."""

from __future__ import annotations

import numpy as np
import pytest

from nsi_jax.errors import LogError
from nsi_jax.identify.log import RobotLog, columns, read_csv, to_csv_text, write_csv

N = 3


def _log(T: int = 50) -> RobotLog:
    rng = np.random.default_rng(0)
    return RobotLog(
        t_s=np.arange(T) * 1e-3,
        q_rad=rng.normal(size=(T, N)),
        qdot_rad_s=rng.normal(size=(T, N)),
        tau_Nm=rng.normal(size=(T, N)),
    )


def _write(tmp_path, text: str):
    p = tmp_path / "log.csv"
    p.write_text(text)
    return p


def _table(log: RobotLog) -> list[list[str]]:
    return [line.split(",") for line in to_csv_text(log).splitlines()]


def _text(rows) -> str:
    return "\n".join(",".join(r) for r in rows) + "\n"


def test_csv_round_trip_is_exact(tmp_path):
    log = _log()
    back = read_csv(write_csv(log, tmp_path / "a.csv"), N)
    for a, b in ((log.t_s, back.t_s), (log.q_rad, back.q_rad), (log.tau_Nm, back.tau_Nm)):
        np.testing.assert_array_equal(a, b)


def test_write_keeps_an_existing_file(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("mine")
    with pytest.raises(LogError, match="exists"):
        write_csv(_log(), p)
    assert p.read_text() == "mine"


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda rows: [[c.replace("dq_2", "qd_2") for c in rows[0]], *rows[1:]],
            r"'dq_2'.*misnamed",
        ),
        (lambda rows: [r[:-1] for r in rows], r"missing column\(s\) \['tau_3'\]"),
        (lambda rows: [rows[0] + ["q_4"], *([*r, "0"] for r in rows[1:])], r"'q_4'.*3 arm joints"),
        (
            lambda rows: [*rows[:5], [rows[5][0], "nan", *rows[5][2:]], *rows[6:]],
            r"'q_1'.*NaN.*row 6",
        ),
        (lambda rows: [*rows[:5], ["x", *rows[5][1:]], *rows[6:]], r"'t' at line 6.*'x'"),
        (
            lambda rows: [rows[0], *rows[1:4], rows[5], rows[4], *rows[6:]],
            r"'t' is not increasing.*sort",
        ),
        (
            lambda rows: [rows[0], *rows[1:10], *rows[12:]],
            r"'t' is unevenly spaced.*refused, not resampled",
        ),
    ],
    ids=["misnamed", "missing", "extra_joint", "nan", "not_a_number", "not_monotonic", "uneven"],
)
def test_bad_logs_name_the_column(tmp_path, edit, match):
    rows = _table(_log())
    with pytest.raises(LogError, match=match):
        read_csv(_write(tmp_path, _text(edit(rows))), N)


def test_wrong_joint_count_says_which_robot(tmp_path):
    p = write_csv(_log(), tmp_path / "a.csv")
    with pytest.raises(LogError, match=r"missing column.*q_4.*4-joint robot"):
        read_csv(p, 4)


def test_header_is_the_documented_one():
    assert columns(2) == ["t", "q_1", "q_2", "dq_1", "dq_2", "tau_1", "tau_2"]


def test_bag_round_trip_and_its_errors(tmp_path):
    from conftest import get_robot

    from nsi_jax.identify.bag import read_bag, write_bag

    robot = get_robot("arm6")
    rng = np.random.default_rng(1)
    T, n = 40, robot.n
    log = RobotLog(
        t_s=np.arange(T) * 1e-3,
        q_rad=rng.normal(size=(T, n)),
        qdot_rad_s=rng.normal(size=(T, n)),
        tau_Nm=rng.normal(size=(T, n)),
    )
    names = [f"j{i}" for i in range(n)]
    bag = write_bag(log, tmp_path / "bag", names[::-1])  # stored in another order
    back = read_bag(bag, robot, joint_names=names[::-1])
    np.testing.assert_allclose(back.t_s, log.t_s, atol=1e-9)
    for a, b in (
        (log.q_rad, back.q_rad),
        (log.qdot_rad_s, back.qdot_rad_s),
        (log.tau_Nm, back.tau_Nm),
    ):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(LogError, match=r"no topic '/cmd'.*--torque-topic"):
        read_bag(bag, robot, torque_topic="/cmd", joint_names=names)
    with pytest.raises(LogError, match=r"joint\(s\) \['x'\].*--joint-names"):
        read_bag(bag, robot, joint_names=["x", *names[1:]])
    with pytest.raises(LogError, match="exists"):
        write_bag(log, bag, names)


def test_identify_help_imports_no_numpy():
    """The command's parser is built before numpy and jax start (the option names live in
    nsi_jax/identify/names.py): ``nsi-jax identify --help`` imports none of the heavy
    packages."""
    import json
    import os
    import subprocess
    import sys

    code = (
        "import json, sys\nfrom tuning.cli import main\ntry:\n    main(['identify', '--help'])\n"
        "except SystemExit as e:\n    code = e.code\n"
        "heavy = {'numpy', 'jax', 'mujoco', 'scipy', 'matplotlib', 'rosbags'}\n"
        "print('RESULT ' + json.dumps({'code': code, "
        "'heavy': sorted({m.split('.')[0] for m in sys.modules} & heavy)}))"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, p.stderr[-2000:]
    assert json.loads(line[len("RESULT ") :]) == {"code": 0, "heavy": []}
    assert "--max-windows" in p.stdout
