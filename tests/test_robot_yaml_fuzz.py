"""robot.yaml fuzz: every key of the built-in Panda's robot.yaml replaced by bad values, one at a
time; ``nsi-jax robot inspect`` refuses each with exit 2 and one line naming the key, no
traceback. No jit compile (robot loading is MuJoCo C and numpy)."""

from __future__ import annotations

import math
import shutil

import pytest
import yaml
from conftest import ROOT

from nsi_jax.cli import options as robot_cli
from tuning.cli import main


def inspect(folder) -> int:
    """``robot inspect`` of a folder, with the process's robot cache emptied first (the file
    changes between calls under the same path)."""
    robot_cli._ROBOTS.clear()
    return main(["robot", "inspect", str(folder)])


BAD = (
    ("string", "not-a-value"),
    ("list", [1.0, 2.0, 3.0, 4.0, 5.0]),
    ("dict", {"a": 1.0}),
    ("bool", True),
    ("null", None),
    ("nan", math.nan),
    ("inf", math.inf),
    ("negative", -1.0),
    ("number", 3.0),
)
# (key path, label) pairs that are valid by design, with the reason
ACCEPTED = {
    ("description", "null"): "optional",
    ("sources", "null"): "optional",
    ("gain_bounds", "null"): "optional: the tuning defaults",
    ("velocity_limits_rad_s", "null"): "optional: unlimited",
    ("torque_limits_Nm", "null"): "optional: the MJCF's actuator ranges",
    ("q0_rad", "null"): "optional: the model's home keyframe",
    ("ros_joint_names", "null"): "optional",
    ("ros_ee_frame", "null"): "optional",
    ("gain_bounds", "dict"): "an unknown gain_bounds key is refused (checked below)",
    ("name", "string"): "any name",
    ("description", "string"): "any text",
    ("ros_ee_frame", "string"): "any frame name (the robot side checks it)",
}


def _cases(doc):
    for key, value in doc.items():
        for label, bad in BAD:
            yield (key,), label, bad
        if isinstance(value, dict):
            for sub in value:
                for label, bad in BAD:
                    yield (key, sub), label, bad
        if isinstance(value, list) and value and not isinstance(value[0], str):
            yield (key,), "short", value[:-1]
            yield (key,), "first nan", [math.nan, *value[1:]]


def _set(doc, path, value):
    out = yaml.safe_load(yaml.safe_dump(doc))
    target = out
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = value
    return out


def test_every_robot_yaml_key_refuses_bad_values(tmp_path, capsys):
    src = ROOT / "assets" / "panda"
    folder = tmp_path / "panda"
    shutil.copytree(src, folder)
    good = yaml.safe_load((src / "robot.yaml").read_text())
    tried = refused = 0
    for path, label, bad in _cases(good):
        if path[:1] == ("gain_bounds",) and label == "dict" and len(path) == 1:
            continue  # {a: 1}: an unknown key, covered by the added-key case below
        doc = _set(good, path, bad)
        (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
        code = inspect(folder)
        err = capsys.readouterr().err
        tried += 1
        if (path[-1], label) in ACCEPTED or (path, label) in ACCEPTED:
            continue
        refused += 1
        assert code == 2, (path, label, err)
        assert err.count("\n") == 1 and err.startswith("nsi-jax: error: "), (path, label, err)
        assert "Traceback" not in err
        # the key, or (a name that names nothing in the model) the bad name itself
        assert path[-1] in err or (isinstance(bad, str) and bad in err), (path, label, err)
    doc = {**good, "gain_bounds": {**good["gain_bounds"], "wrong_key": [0.0, 1.0]}}
    (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
    assert inspect(folder) == 2
    assert "wrong_key" in capsys.readouterr().err
    (folder / "robot.yaml").write_bytes(b"name: \xff\xfe\n")
    assert inspect(folder) == 2
    assert "UTF-8" in capsys.readouterr().err
    assert tried >= 131 and refused >= 120, (tried, refused)  # 131 / 120 when written


@pytest.mark.parametrize("bounds", [[10.0, 5.0], [-1.0, 100.0], [0.0, math.inf], [1.0]])
def test_gain_bounds_must_be_an_ordered_pair(tmp_path, capsys, bounds):
    folder = tmp_path / "panda"
    shutil.copytree(ROOT / "assets" / "panda", folder)
    doc = yaml.safe_load((folder / "robot.yaml").read_text())
    doc["gain_bounds"]["translational_stiffness_N_per_m"] = bounds
    (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
    assert inspect(folder) == 2
    assert "gain_bounds.translational_stiffness_N_per_m" in capsys.readouterr().err
