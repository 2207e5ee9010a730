"""A fuzz pass over the command line: bad values for every option and for every key of every
input file, each refused with exit status 2 and ONE line ``nsi-jax: error: ...`` naming the
option or key, no traceback, nothing written.

Deterministic (no random draws: every key gets every kind of bad value, in a fixed order). Each
case starts from a known-good file or command line and changes ONE thing: the value of one key
(wrong type, non-finite, negative, zero, huge, wrong length), one key removed or one unknown key
added, or the whole file (empty, not YAML, not UTF-8, a folder, missing). Covered so far: the
EpisodeSpec (``simulate --spec``), the objective (``tune --objective``), canonical gains
(``simulate --gains``, ``export``, ``check``, with the ``meta`` they read).

Nothing slow may run: ``engine.simulate``, ``tuning.objective.make_problem`` and
``tuning.check.evaluate`` are replaced by a trap that raises :class:`_Reached`; a bad value
that gets that far was not refused before the compile and fails its case. The known-good
baselines reach the trap (that shows the harness feeds the commands valid input).

A change that is not an error by design is returned, with its reason, by the ``_*_accepted``
rules; such a case must then run cleanly (exit 0 or reach the trap), and a refusal there
fails too, so the rules cannot go stale.
"""

from __future__ import annotations

import copy
import math
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

from nsi_jax.files.gains_io import gains_to_dict
from tuning import cli

BOGUS_KEY = "bogus_key"


class _Reached(BaseException):
    """The command got past its input checks to the slow part (a compile)."""


def _trap(*_a, **_k):
    raise _Reached


@pytest.fixture
def trapped(monkeypatch):
    import nsi_jax.simulation.engine
    import tuning.check
    import tuning.objective

    monkeypatch.setattr(nsi_jax.simulation.engine, "simulate", _trap)
    monkeypatch.setattr(tuning.objective, "make_problem", _trap)
    monkeypatch.setattr(tuning.check, "evaluate", _trap)


# -- running one case ------------------------------------------------------------------------


def _listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _run(argv: list[str], capsys) -> tuple[object, str]:
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    except _Reached:
        code = "reached the compile"
    except Exception as e:
        code = f"raised {type(e).__name__}: {e}"
    _, err = capsys.readouterr()
    return code, err


def _verdict(code, err: str, names: tuple[str, ...], work: Path, before: set[str]) -> str | None:
    """None if the case was refused as it must be, else what was wrong."""
    lines = err.strip("\n").split("\n") if err.strip() else []
    if code != 2:
        return f"exit {code!r}"
    if "Traceback" in err:
        return "traceback"
    if len(lines) != 1:
        return f"{len(lines)} lines on stderr: {err!r}"
    line = lines[0]
    if not line.startswith("nsi-jax: error: "):
        return f"not an nsi-jax error line: {line!r}"
    if not any(n in line for n in names):
        return f"does not name {names[0]!r}: {line!r}"
    after = _listing(work)
    if after != before:
        return f"wrote {sorted(after - before)}"
    return None


class Fuzz:
    """Counts the cases and collects the ones not refused as they must be."""

    def __init__(self, capsys, tmp: Path):
        self.capsys = capsys
        self.inputs = tmp / "in"  # the cases' input files
        self.work = tmp / "out"  # every output path of a case lies in here; watched
        self.work.mkdir()
        self.tried: dict[str, int] = {}
        self.failures: list[str] = []
        self.accepted: list[str] = []

    def case(self, group: str, label: str, argv: list[str], names: tuple[str, ...], ok=None):
        """Run ``argv``; it must be refused naming one of ``names``, unless ``ok`` (a reason
        the change is valid by design): then it must not fail in any other way."""
        self.tried[group] = self.tried.get(group, 0) + 1
        before = _listing(self.work)
        code, err = _run(argv, self.capsys)
        written = _listing(self.work) - before
        try:
            self._judge(group, label, code, err, names, before, ok)
        finally:  # the next case starts from the same folder
            for name in sorted(written, reverse=True):
                p = self.work / name
                shutil.rmtree(p) if p.is_dir() else p.unlink()

    def _judge(self, group, label, code, err, names, before, ok) -> None:
        if ok is not None:
            if "Traceback" in err or code not in (0, "reached the compile"):
                self.failures.append(
                    f"{group}: {label}: (accepted by design) exit {code!r} {err!r}"
                )
            self.accepted.append(f"{group}: {label}: {ok}")
            return
        bad = _verdict(code, err, names, self.work, before)
        if bad is not None:
            self.failures.append(f"{group}: {label}: {bad}")

    def report(self) -> str:
        total = sum(self.tried.values())
        per = ", ".join(f"{k} {v}" for k, v in sorted(self.tried.items()))
        return f"{total} cases ({per})"

    def check(self) -> None:
        print(f"\nfuzz: {self.report()}; {len(self.accepted)} accepted by design")
        assert not self.failures, f"{len(self.failures)} not refused:\n" + "\n".join(self.failures)


# -- mutations of a YAML document ------------------------------------------------------------

_NUMBERS = (
    ("nan", math.nan),
    ("inf", math.inf),
    ("-inf", -math.inf),
    ("negative", -1.0),
    ("zero", 0),
    ("huge", 1e300),
)
_NUMERIC = {"negative", "zero", "huge"}
_TYPES = (
    ("string", "not-a-value"),
    ("list", [1.0, 2.0, 3.0, 4.0, 5.0]),  # a length no key of these files has
    ("dict", {"a": 1.0}),
    ("bool", True),
    ("null", None),
)


def _paths(doc, prefix=()) -> Iterator[tuple]:
    """Every key path of the nested mappings in ``doc`` (depth first, parents first)."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _set(doc, path, value):
    _get(doc, path[:-1])[path[-1]] = value


def _bad_values(value) -> list[tuple[str, object]]:
    out = [*_TYPES, *_NUMBERS]
    if isinstance(value, list) and value:
        out += [
            ("short list", value[:-1]),
            ("long list", [*value, value[-1]]),
            ("empty list", []),
            ("element string", ["x", *value[1:]]),
            ("element nan", [math.nan, *value[1:]]),
            ("element negative", [-1.0, *value[1:]]),
        ]
    if isinstance(value, dict):
        out.append(("empty mapping", {}))
    if isinstance(value, bool):  # the other bool is a valid value of a bool key
        out = [(k, v) for k, v in out if k != "bool"]
    return [(k, v) for k, v in out if not (type(v) is type(value) and v == value)]


def mutations(doc: dict) -> Iterator[tuple[tuple, str, dict]]:
    """(key path, label, mutated copy of ``doc``): one change each."""
    yield (), "unknown key added at the top", {**copy.deepcopy(doc), BOGUS_KEY: 1.0}
    for path in _paths(doc):
        value = _get(doc, path)
        for label, bad in _bad_values(value):
            d = copy.deepcopy(doc)
            _set(d, path, bad)
            yield path, label, d
        d = copy.deepcopy(doc)
        del _get(d, path[:-1])[path[-1]]
        yield path, "removed", d
        if isinstance(value, dict):
            d = copy.deepcopy(doc)
            _get(d, path)[BOGUS_KEY] = 1.0
            yield (*path, BOGUS_KEY), "unknown key added", d


FILE_CASES: tuple[tuple[str, Callable[[Path], None]], ...] = (
    ("empty file", lambda p: p.write_text("")),
    ("YAML syntax error", lambda p: p.write_text("a: [1, 2\nb: : :\n")),
    ("not UTF-8", lambda p: p.write_bytes(b"key: \xff\xfe\x80 value\n")),
    ("a list at the top", lambda p: p.write_text("- 1\n- 2\n")),
    ("a number at the top", lambda p: p.write_text("3.5\n")),
    ("a folder", lambda p: p.mkdir()),
    ("missing", lambda p: None),
)


def _dump(path: Path, doc) -> Path:
    # libyaml where PyYAML has it: ~1000 files per test, ten times faster than pure Python
    path.write_text(
        yaml.dump(doc, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False)
    )
    return path


def fuzz_file(
    fz: Fuzz,
    group: str,
    good: dict,
    argv: Callable[[Path], list[str]],
    accepted: Callable[[tuple, str, object], str | None],
    name: str = "input.yaml",
    file_names: tuple[str, ...] = (),
    file_ok: dict[str, str] | None = None,
) -> None:
    """Every mutation of ``good`` and every bad file, through ``argv(path)``."""
    n = 0
    for path, label, doc in mutations(good):
        n += 1
        p = _dump(_mkdir(fz, group, n) / name, doc)
        key = str(path[-1]) if path else BOGUS_KEY
        original = good if not path else _get(good, path) if label != "unknown key added" else 1.0
        ok = accepted(path, label, original)
        fz.case(
            group,
            f"{'.'.join(map(str, path)) or '<top>'}: {label}",
            argv(p),
            (key,),
            ok=ok,
        )
    for label, make in FILE_CASES:
        n += 1
        p = _mkdir(fz, group, n) / name
        make(p)
        fz.case(
            group,
            f"<file>: {label}",
            argv(p),
            (str(p), *file_names),
            ok=(file_ok or {}).get(label),
        )


def _mkdir(fz: Fuzz, group: str, n: int) -> Path:
    folder = fz.inputs / f"{group}-{n}"
    folder.mkdir(parents=True)
    return folder


# -- the input files -------------------------------------------------------------------------

NO_SLOW = ["--no-cache", "--no-progress"]


def _spec_doc() -> dict:
    from tuning.objective import DEFAULT_SPEC

    doc = DEFAULT_SPEC.to_dict()
    doc["pushes"]["bodies"] = ["link6", "link7"]
    doc["wrench"] = {"force_N": [1.0, 0.0, 0.0], "torque_Nm": [0.0, 0.1, 0.0]}
    return doc


HUGE_OK = "a finite value: the spec sets no upper bound; the run flags what diverges"
ZERO_OK = "zero turns it off (>= 0 by design)"


def _scalar(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number_fits(label: str, original) -> bool:
    """Whether the number of ``label`` has the type of ``original``: no number fits a list,
    string or mapping; of -1.0, 0 and 1e300 only 0 is an integer."""
    return isinstance(original, float) or (_scalar(original) and label == "zero")


def _spec_accepted(path: tuple, label: str, original=None) -> str | None:
    """Changes of an EpisodeSpec that are valid by design (``original``: the value changed)."""
    key = path[-1] if path else ""
    if label in _NUMERIC and not _number_fits(label, original):
        return None
    if label in ("removed", "empty mapping"):
        return "every spec key has a default"
    if label == "zero" and key in ZERO_KEYS:
        return ZERO_OK
    if label == "huge" and key not in ("duration_s", "control_dt_s"):
        return HUGE_OK
    if label == "element negative" and path[0] == "wrench":
        return "a wrench pushes either way"
    if key == "bodies" and label in ("short list", "long list", "empty list"):
        return "any list of body names (a repeated one is drawn more often; [] = the default)"
    if key == "torque_rate_limit_Nm_per_s" and label == "null":
        return "null: no torque-rate limit"
    return None


ZERO_KEYS = {
    "radius_m",
    "count",
    "payload_com_m",
    "initial_offset_rad",
    "q_noise_rad",
    "qdot_noise_rad_s",
}


def test_fuzz_spec(tmp_path, capsys, trapped):
    fz = Fuzz(capsys, tmp_path)
    out = str(fz.work / "run")
    argv = lambda p: ["simulate", *NO_SLOW, "--episodes", "2", "--out", out, "--spec", str(p)]  # noqa: E731
    fz.case("baseline", "spec", argv(_dump(tmp_path / "good.yaml", _spec_doc())), (), ok="good")
    fuzz_file(
        fz,
        "spec",
        _spec_doc(),
        argv,
        _spec_accepted,
        file_names=("--spec",),
        file_ok={"empty file": "an empty spec is the default spec"},
    )
    fz.check()


def _objective_accepted(path: tuple, label: str, original=None) -> str | None:
    key = path[-1] if path else ""
    if label in _NUMERIC and not _number_fits(label, original):
        return None
    if label in ("removed", "empty mapping"):
        return "every objective key has a default"
    if label == "zero" and key.startswith("w_"):
        return "a zero weight drops that term (>= 0 by design)"
    if label == "huge":
        return "a finite weight or scale: no upper bound by design"
    return None


def test_fuzz_objective(tmp_path, capsys, trapped):
    from tuning.objective import ObjectiveSpec

    fz = Fuzz(capsys, tmp_path)
    out = str(fz.work / "run")
    argv = lambda p: ["tune", *NO_SLOW, "--out", out, "--objective", str(p)]  # noqa: E731
    good = {"objective": ObjectiveSpec().to_dict()}
    fz.case("baseline", "objective", argv(_dump(tmp_path / "good.yaml", good)), (), ok="good")
    fuzz_file(
        fz,
        "objective",
        good,
        argv,
        _objective_accepted,
        file_names=("--objective",),
        file_ok={"empty file": "an empty objective is the default objective"},
    )
    fz.check()


def _gains_doc(meta: bool) -> dict:
    import nsi_jax

    robot = nsi_jax.load_robot("panda")
    doc = gains_to_dict(nsi_jax.Gains.default(robot), robot)
    if meta:  # what export and check read of a tune's meta
        doc["meta"] = {
            "spec": {"timing": {"duration_s": 0.5}},  # the spec's keys: test_fuzz_spec
            "objective": {"w_null": 0.1},
            "settings": {"seed": 0, "heldout": 8},
            "heldout_seed": 1000003,
            "risk": "mean",
            "heldout": {"before": {"loss": 2.0}, "after": {"loss": 1.0, "rms_pos_mm": 1.0}},
            "margins": {
                "peak_limit_mm": 50.0,
                "nominal_passes": True,
                "episodes": 8,
                "extra_delay_steps": 3,
                "extra_delay_ms": 3.0,
                "extra_delay_at_search_limit": False,
                "payload_kg": 1.5,
                "payload_at_search_limit": False,
            },
        }
    return doc


def _gains_accepted(path: tuple, label: str, original=None) -> str | None:
    if path[:1] == ("meta",):
        return _meta_accepted(path[1:], label, original)
    if label == "zero" and path[0] == "nullspace" and isinstance(original, list):
        return "null-space gains may be 0 (one number is used for every joint)"
    return None


group_of_run: dict[str, str] = {}


def _meta_accepted(path: tuple, label: str, original=None) -> str | None:
    """meta is free-form provenance; what export and check read of it must be valid, and
    every part of it may be absent (then the tuning defaults apply, or nothing is shown)."""
    key = path[-1] if path else ""
    if path == ("spec",) and label in ("removed", "null", "empty mapping"):
        return "no recorded spec: the tuning scenario"
    if path[:1] == ("spec",):
        return _spec_accepted(path[1:], label, original)
    if path[:1] == ("objective",) and len(path) > 1:
        return _objective_accepted(path[1:], label, original)
    if path[:1] == ("margins",) and group_of_run.get("now") == "check":
        return "check does not read meta.margins (it writes them with --record)"
    mappings = (
        (),
        ("objective",),
        ("settings",),
        ("heldout",),
        ("heldout", "before"),
        ("heldout", "after"),
    )
    optional = label in ("removed", "null", "unknown key added") or (
        label in ("empty mapping", "dict") and path in mappings
    )
    if label == "dict" and path == ("objective",):
        optional = False  # {a: 1}: an unknown weight
    if label == "null" and key.endswith("_at_search_limit"):
        optional = False
    if path[:1] == ("margins",) and key in (
        "nominal_passes",
        "extra_delay_steps",
        "extra_delay_ms",
        "payload_kg",
    ):
        optional = False  # what the header prints
    if key == "risk" and label == "null":
        optional = False
    if optional:
        return "every part of meta is optional provenance (unknown keys are kept, not read)"
    if (
        label in ("nan", "inf", "-inf")
        and path[:1] == ("heldout",)
        and key != "loss"
        and isinstance(original, float)
    ):
        return "a recorded figure may be NaN (no settling window: shown as n/a); not the loss"
    if label in _NUMERIC and _number_fits(label, original):
        if path[:1] in (("heldout",), ("margins",)):
            return "a recorded figure is shown and compared, never used as a setting"
        if key in ("seed", "heldout_seed") and label == "zero":
            return "any integer seed"
    return None


def test_fuzz_gains_simulate(tmp_path, capsys, trapped):
    fz = Fuzz(capsys, tmp_path)
    out = str(fz.work / "run")
    argv = lambda p: ["simulate", *NO_SLOW, "--episodes", "2", "--out", out, "--gains", str(p)]  # noqa: E731
    good = _gains_doc(meta=False)
    fz.case("baseline", "gains", argv(_dump(tmp_path / "good.yaml", good)), (), ok="good")
    fuzz_file(fz, "gains", good, argv, _gains_accepted, file_names=("--gains",))
    fz.check()


def test_fuzz_gains_export_and_check(tmp_path, capsys, trapped):
    fz = Fuzz(capsys, tmp_path)
    out = fz.work / "out.yaml"
    exp = lambda p: ["export", str(p), "--format", "crisp", "-o", str(out)]  # noqa: E731
    chk = lambda p: ["check", str(p), "--no-cache", "--no-margins"]  # noqa: E731
    good = _gains_doc(meta=True)
    fz.case("baseline", "export", exp(_dump(tmp_path / "good.yaml", good)), (), ok="good")
    fz.case("baseline", "check", chk(tmp_path / "good.yaml"), (), ok="good")
    group_of_run["now"] = "export"
    fuzz_file(fz, "gains (export)", good, exp, _gains_accepted)
    group_of_run["now"] = "check"
    fuzz_file(fz, "gains (check)", good, chk, _gains_accepted)
    fz.check()


# -- every option that takes a number, from the parser itself ------------------------------------

_NUMBER_BAD = (("text", "abc"), ("nan", "nan"), ("inf", "inf"), ("-inf", "-inf"))


def _numeric_options(command: str) -> list[tuple[str, type]]:
    """(option, int | float) of every option of ``command`` that argparse converts to a
    number (new options are fuzzed without editing this test)."""
    import argparse

    from nsi_jax import cli as base

    parser = base.build_parser((cli.EXTENSION,))
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for action in sub.choices[command]._actions:
        if action.option_strings and action.type in (int, float) and action.nargs in (None, 1):
            out.append((action.option_strings[0], action.type))
    return out


@pytest.mark.parametrize("command", ["simulate", "tune", "check", "identify"])
def test_fuzz_numeric_options(tmp_path, capsys, trapped, command):
    """Text, NaN and infinities for every numeric option: refused in one line naming it (an
    int option refuses all four at parse time; a float option must refuse them itself)."""
    fz = Fuzz(capsys, tmp_path)
    good = _dump(tmp_path / "good.yaml", _gains_doc(meta=True))
    base = {
        "simulate": ["simulate", *NO_SLOW, "--episodes", "2", "--out", str(fz.work / "run")],
        "tune": ["tune", *NO_SLOW, "--out", str(fz.work / "run")],
        "check": ["check", str(good), "--no-cache"],
        "identify": ["identify", str(good), "--out", str(fz.work / "run")],
    }[command]
    options = _numeric_options(command)
    assert len(options) >= 3, options  # the walk found the parser's options
    for option, _kind in options:
        for label, value in _NUMBER_BAD:
            fz.case(command, f"{option} {label}", [*base, option, value], (option,))
    fz.check()


# -- robot-side files: every key of an exported file, for each controller ------------------------

_SIDE_BAD = (
    ("string", "not-a-value"),
    ("list", [1.0, 2.0, 3.0, 4.0, 5.0]),
    ("dict", {"a": 1.0}),
    ("null", None),
    ("nan", math.nan),
    ("inf", math.inf),
)


@pytest.mark.parametrize("family", ["franka_ros2", "crisp", "cartesian_impedance_controller"])
def test_fuzz_robot_side_files(tmp_path, capsys, family):
    """Each numeric key of an exported file (default gains, the Panda) replaced by values of the
    wrong type, NaN or infinity, one key unknown, each stiffness removed: ``import`` refuses
    every case in one line naming the key, and writes nothing. (The controller would refuse to
    load the first ones and ignore an unknown key; a removed stiffness it would take at its
    declared default, which import refuses instead: a file that does not state its gains.)"""
    import nsi_jax
    from nsi_jax import robot_formats as rf
    from nsi_jax.robot_formats import common

    panda = nsi_jax.load_robot("panda")
    fz = Fuzz(capsys, tmp_path)
    gains = nsi_jax.Gains.diagonal(panda.n, task_damping="unit_mass", null_damping="unit_mass")
    rsg, ch, _ = rf.convert(gains, panda, family)
    good_path = tmp_path / "good.yaml"
    rf.write(good_path, rsg, panda, prior_changes=ch)
    ((name, entry),) = yaml.safe_load(good_path.read_text()).items()
    flat = common.flatten(entry["ros__parameters"], "good")
    out = fz.work / "canonical.yaml"

    def argv(params) -> list[str]:
        p = fz.inputs / "side.yaml"
        p.parent.mkdir(exist_ok=True)
        p.write_text(yaml.safe_dump({name: {"ros__parameters": params}}))
        return ["import", str(p), "--format", family, "-o", str(out)]

    fz.case("baseline", family, argv(flat), (), ok="good")
    for key, value in flat.items():
        if isinstance(value, bool) or not isinstance(value, float):
            continue  # names and flags: their declared types are checked the same way
        for label, bad in _SIDE_BAD:
            fz.case(family, f"{key} {label}", argv({**flat, key: bad}), (key,))
    for key in rf.format_module(family).STIFFNESS_KEYS if family != "franka_ros2" else (
        "translational_stiffness", "rotational_stiffness", "nullspace_stiffness"
    ):  # fmt: skip
        fz.case(family, f"{key} removed", argv({k: v for k, v in flat.items() if k != key}), (key,))
    fz.case(family, "unknown key", argv({**flat, "no_such_gain": 1.0}), ("no_such_gain",))
    fz.check()
