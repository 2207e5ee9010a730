"""Start-up cost: ``--help`` and error paths import no jax, ``import nsi_jax`` is lazy, and
``nsi-jax bench startup`` (its argument parsing, summary and table on fake numbers, and the
``--timings`` record it reads). Import checks run in fresh interpreters; none compiles anything.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import CACHE_ROOT, FIXTURES

from nsi_jax import cli
from nsi_jax.benchmarks import startup
from nsi_jax.cli import bench
from nsi_jax.runtime import _timings, cache

HEAVY = ("jax", "jaxlib", "mujoco", "matplotlib", "tqdm")
FLAG = "--xla_cpu_use_fusion_emitters=false"

# Runs nsi_jax.cli.main(argv) and reports the exit code and which heavy packages got imported.
_CLI_PROBE = r"""
import json, sys
from nsi_jax.cli import main
try:
    code = main(json.loads(sys.argv[1]))
except SystemExit as e:
    code = e.code
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(json.loads(sys.argv[2])))
print("RESULT " + json.dumps({"code": code, "heavy": heavy}))
"""


def _python(code: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _result(p: subprocess.CompletedProcess) -> dict:
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, p.stdout[-2000:] + p.stderr[-2000:]
    return json.loads(line[len("RESULT ") :])


def _cli(argv: list[str]) -> tuple[dict, subprocess.CompletedProcess]:
    p = _python(_CLI_PROBE, json.dumps(argv), json.dumps(HEAVY))
    return _result(p), p


@pytest.mark.parametrize(
    "argv",
    [["--help"], ["simulate", "--help"], ["bench", "--help"], ["bench", "startup", "--help"]],
)
def test_help_imports_no_heavy_package(argv):
    res, p = _cli(argv)
    assert res["code"] == 0, p.stderr
    assert res["heavy"] == [], res
    assert "usage:" in p.stdout


@pytest.mark.parametrize(
    "argv, field",
    [
        (["simulate", "--episodes", "-1", "--out", "{d}/out"], "--episodes"),
        (["simulate", "--duration", "0", "--out", "{d}/out"], "--duration"),
        (["simulate", "--chunk-size", "0", "--out", "{d}/out"], "--chunk-size"),
        (["simulate", "--out", "{d}/full"], "--out"),  # not empty
        (["simulate", "--spec", "{d}/missing.yaml", "--out", "{d}/out"], "--spec"),
        (["simulate", "--gains", "{d}/missing.yaml", "--out", "{d}/out"], "--gains"),
        (["simulate", "--episodes", "many", "--out", "{d}/out"], "--episodes"),  # argparse
        (["simulate"], "--out"),  # required option missing
        (["bench", "nosuch"], "nosuch"),
    ],
)
def test_argument_errors_import_no_heavy_package(tmp_path, argv, field):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("x")
    res, p = _cli([a.replace("{d}", str(tmp_path)) for a in argv])
    assert res["code"] == 2
    assert res["heavy"] == [], res
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("nsi-jax: error:"), p.stderr
    assert field in p.stderr, p.stderr
    assert not (tmp_path / "out").exists()  # nothing created
    assert [f.name for f in (tmp_path / "full").iterdir()] == ["mine.txt"]


def test_help_and_error_are_fast():
    """Whole processes, generous bound (a shared 2-core machine): with jax imported these took
    2.6-3.3 s each; without, about 0.06 s."""
    for argv in (["--help"], ["simulate", "--episodes", "-1", "--out", "x"]):
        t = time.perf_counter()
        _python("import sys; from nsi_jax.cli import main; sys.exit(main(sys.argv[1:]))", *argv)
        assert time.perf_counter() - t < 1.5, argv


def test_benchmark_argument_error_imports_no_heavy_package():
    res, p = _cli(["bench", "startup", "--repeats", "0"])
    assert res["code"] == 2 and res["heavy"] == []
    assert "--repeats: must be >= 1" in p.stderr


_IMPORT_PROBE = r"""
import json, os, sys
import nsi_jax
r = {"jax_after_import": "jax" in sys.modules, "mujoco_after_import": "mujoco" in sys.modules,
     "flag_at_import": sys.argv[1] in os.environ.get("XLA_FLAGS", "").split(),
     "errors_ok": issubclass(nsi_jax.ConfigError, nsi_jax.NsiJaxError),
     "jax_after_errors": "jax" in sys.modules,
     "dir_has_all": all(n in dir(nsi_jax) for n in nsi_jax.__all__),
     "dir_has_engine": "simulation" in dir(nsi_jax) and "engine" in dir(nsi_jax.simulation)}
from nsi_jax import Gains
r["jax_after_gains"] = "jax" in sys.modules
r["gains_module"] = Gains.__module__
r["missing"] = [n for n in nsi_jax.__all__ if not hasattr(nsi_jax, n)]
r["same_object"] = nsi_jax.load_robot is __import__("nsi_jax.plant.robot").plant.robot.load_robot
r["engine"] = nsi_jax.simulation.engine.__name__
try:
    nsi_jax.no_such_name
    r["attr_error"] = None
except AttributeError as e:
    r["attr_error"] = str(e)
r["in_effect"] = nsi_jax.flag_state()["in_effect"]
print("RESULT " + json.dumps(r))
"""


def test_import_nsi_jax_is_lazy_and_sets_flag():
    r = _result(_python(_IMPORT_PROBE, FLAG))
    assert r["flag_at_import"] and r["in_effect"]
    assert not r["jax_after_import"] and not r["mujoco_after_import"]
    assert r["errors_ok"] and not r["jax_after_errors"]  # the error types need no jax
    assert r["dir_has_all"] and r["dir_has_engine"]
    assert r["jax_after_gains"] and r["gains_module"] == "nsi_jax.law.gains"
    assert r["missing"] == [] and r["same_object"]
    # submodules as attributes after `import nsi_jax`
    assert r["engine"] == "nsi_jax.simulation.engine"
    assert r["attr_error"] == "module 'nsi_jax' has no attribute 'no_such_name'"


def test_public_names_unchanged():
    import nsi_jax

    assert set(nsi_jax.__all__) == {
        *("ConfigError", "NsiJaxError", "RobotFileNotFoundError", "RobotModelError"),
        *("ControllerConfig", "ControllerState", "control", "torque"),
        *("Terms", "make_state", "terms", "Gains", "Target", "flag_state"),
        *("Robot", "builtin_robots", "load_robot"),
        *("EpisodeSpec", "simulate", "load_gains", "save_gains"),
    }
    assert set(nsi_jax._LAZY) <= set(nsi_jax.__all__)


def test_errors_and_xla_modules_need_no_jax():
    code = (
        "import sys, nsi_jax.errors, nsi_jax.runtime._xla, nsi_jax.runtime._timings,"
        " nsi_jax.benchmarks.startup\n"
        "print('RESULT ' + __import__('json').dumps({'heavy': sorted({m.split('.')[0] for m in "
        "sys.modules} & {'jax', 'mujoco', 'numpy', 'matplotlib'})}))"
    )
    assert _result(_python(code))["heavy"] == []


def test_info_and_report_import_no_matplotlib():
    code = (
        "import sys, json\nfrom nsi_jax.cli import main\nfrom nsi_jax.cli.output import Progress\n"
        "import nsi_jax.files.report\n"
        "code = main(['info'])\np = Progress(3, enabled=False)\np(3, 3)\np.close()\n"
        "print('RESULT ' + json.dumps({'code': code, 'first': p.first_chunk_s is not None, "
        "'mpl': 'matplotlib' in sys.modules, 'tqdm': 'tqdm' in sys.modules}))"
    )
    p = _python(code)
    r = _result(p)
    assert r["code"] == 0 and "panda" in p.stdout
    assert not r["mpl"] and not r["tqdm"]  # plots import matplotlib; a hidden bar, no tqdm
    assert r["first"]


# Imports MJX through nsi_jax (optionally after importing trimesh itself), then puts a model with
# mesh geoms on the device: which mesh libraries were loaded when, and a digest of the hulls.
_MESH_PROBE = r"""
import hashlib, json, sys
if sys.argv[1] == "trimesh_first":
    import trimesh
from nsi_jax.plant._mjx import mjx
from mujoco.mjx._src import mesh
after_import = sorted(m for m in ("trimesh", "scipy.spatial") if m in sys.modules)
import mujoco, numpy as np
m = mujoco.MjModel.from_xml_path(sys.argv[2])
hulls = [c for c in mjx.put_model(m)._impl.mesh_convex if c is not None]
h = hashlib.sha256()
for hull in hulls:
    for x in (hull.vert, hull.face, hull.edge):
        h.update(np.asarray(x).tobytes())
import scipy.spatial, trimesh
print("RESULT " + json.dumps({
    "after_import": after_import,
    "hulls": len(hulls),
    "digest": h.hexdigest(),
    "real": [type(scipy.spatial) is type(sys), type(trimesh) is type(sys),
             scipy.spatial.ConvexHull.__module__, trimesh.Trimesh.__module__],
    "mjx_uses_the_real_ones": mesh.spatial.ConvexHull is scipy.spatial.ConvexHull,
}))
"""


def test_mjx_import_defers_the_mesh_libraries_and_hulls_are_unchanged():
    """nsi_jax.plant._mjx imports MJX without trimesh and scipy.spatial (0.7 s); a mesh model loads
    them when it needs them, with the same convex hulls as when trimesh was imported first, and
    the modules a later ``import`` gives are the real ones."""
    model = str(FIXTURES / "panda_public" / "panda_hand.xml")
    deferred = _result(_python(_MESH_PROBE, "deferred", model))
    first = _result(_python(_MESH_PROBE, "trimesh_first", model))
    assert deferred["after_import"] == []
    assert "trimesh" in first["after_import"]  # already imported (with scipy.spatial): kept
    assert deferred["hulls"] == first["hulls"] >= 1
    assert deferred["digest"] == first["digest"]
    for r in (deferred, first):
        assert r["real"][:2] == [True, True]
        assert r["real"][2].startswith("scipy.spatial") and r["real"][3].startswith("trimesh")
        assert r["mjx_uses_the_real_ones"]


SIM = ["simulate", "--episodes", "3", "--duration", "0.05", "--chunk-size", "2", "--no-progress"]


def test_console_exit_keeps_the_output_and_the_status(tmp_path):
    """``python -m tuning.cli`` (like the installed ``nsi-jax``) leaves through
    ``nsi_jax.cli.exit_now`` (``os._exit`` after flushing): a command that imported jax still
    prints all of its piped output, a command's status is ``main``'s (0, and 2 for bad input),
    and a ``simulate`` writes its four outputs in full."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["NSI_JAX_CACHE_DIR"] = str(CACHE_ROOT)  # the suite's: test_cli's simulate program

    def cli(*argv: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "tuning.cli", *argv]
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)

    info = cli("info")
    assert info.returncode == 0, info.stderr[-2000:]
    assert "XLA flag" in info.stdout and "panda" in info.stdout
    assert info.stdout.endswith("\n")  # the last line reached the pipe
    bad = cli("simulate", "--episodes", "0", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "--episodes" in bad.stderr
    out = tmp_path / "sim"
    sim = cli(*SIM, "--out", str(out))  # test_cli's run: one compile per suite
    assert sim.returncode == 0, sim.stderr[-2000:]
    assert "wrote metrics.json" in sim.stdout
    doc = json.loads((out / "metrics.json").read_text())  # complete JSON, not cut off
    assert doc["meta"]["episodes"] == 3
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["metrics.json", "episodes.csv", "envelope.png", "by_body.png"]
    )
    assert all((out / name).stat().st_size > 0 for name in ("envelope.png", "by_body.png"))


# ---------------------------------------------------------------------------------------------
# the --timings record


def test_union_length_counts_overlaps_once():
    spans = [(0.0, 2.0), (1.0, 3.0), (1.5, 1.8), (5.0, 6.0)]
    assert _timings.union_length(spans) == pytest.approx(4.0, abs=1e-12)
    assert _timings.union_length(spans, 1.0, 5.5) == pytest.approx(2.5, abs=1e-12)
    assert _timings.union_length([]) == 0.0


def test_phases_record_round_trip():
    ph = _timings.Phases()
    with ph("import"):
        pass
    ph.spans["trace"] += [(ph.t0, ph.t0 + 0.25), (ph.t0 + 0.1, ph.t0 + 0.2)]
    with ph("simulate"):
        time.sleep(0.01)
    doc = _timings.parse_line("some output\n" + ph.line() + "\n")
    assert doc is not None and set(doc["phases_s"]) == {"import", "simulate"}
    assert doc["jax_s"]["trace"] == pytest.approx(0.25, abs=1e-3)
    assert doc["phases_s"]["simulate"] >= 0.01
    assert doc["total_s"] >= doc["phases_s"]["simulate"]
    assert _timings.parse_line("nsi-jax: timings {not json") is None
    assert _timings.parse_line("nothing here") is None


# ---------------------------------------------------------------------------------------------
# nsi-jax bench startup on fake numbers


def _fake_run(label, wall, episodes=8, duration=0.05, steady=None, timings=True):
    t = {
        "phases_s": {"import": 2.0, "load_robot": 0.2, "simulate": wall - 4.0, "write": 1.0},
        "jax_by_phase_s": {"simulate": {"trace": 3.0, "lower": 0.5, "compile": wall - 8.0}},
        "jax_s": {"trace": 3.1, "lower": 0.5, "compile": wall - 8.0},
        "total_s": wall - 0.5,
        "counts": {"cache_hits": 2, "cache_misses": 0},
    }
    return {
        "label": label,
        "episodes": episodes,
        "duration_s": duration,
        "steps": round(duration * 1000),
        "wall_s": wall,
        "timings": t if timings else None,
        "wall_times_s": {"env_steps_per_s_after_first_chunk": steady},
        "versions": {"nsi_jax": "0.1.0", "jax": "0.10.2", "mujoco": "3.17.0"},
        "devices": ["cpu:0"],
    }


def _fake_raw():
    return {
        "tiny_cold": _fake_run("tiny_cold", 40.0),
        "tiny_warm": [_fake_run("w1", 10.0), _fake_run("w2", 9.0), _fake_run("w3", 12.0)],
        "large_fill": _fake_run("large_fill", 90.0, 1024, 1.0, steady=40_000.0),
        "large_warm": _fake_run("large_warm", 32.0, 1024, 1.0, steady=40_000.0),
    }


def test_bench_startup_summary_on_fake_numbers():
    s = startup.summarize(_fake_raw())
    t, g = s["tiny"], s["large"]
    assert t["cold_s"] == 40.0 and t["warm_s"] == 10.0  # median of 10, 9, 12
    assert t["warm_over_cold"] == pytest.approx(0.25)
    assert not t["cold_ok"] and not t["warm_ok"]
    b = t["breakdown_warm"]
    assert b["simulate"] == 6.0 and b["trace"] == 3.0 and b["run"] == pytest.approx(0.5)
    assert b["interpreter_and_exit"] == pytest.approx(0.5)
    assert b["other"] == pytest.approx(10.0 - 0.5 - (2.0 + 0.2 + 6.0 + 1.0))
    assert g["whole_env_steps_per_s"] == pytest.approx(1024 * 1000 / 32.0)  # 32,000
    assert g["whole_over_steady"] == pytest.approx(0.8) and g["ok"]
    assert g["fixed_s"] == pytest.approx(32.0 - 1024 * 1000 / 40_000.0)  # 6.4 s not simulating

    text = startup.format_table(s)
    assert "40.0 s" in text and "10.0 s" in text and "median of 3" in text
    assert "0.25" in text and "0.80" in text and "32,000 env-steps/s" in text
    assert "40,000 env-steps/s" in text and "6.40 s" in text
    assert text.count("NO") == 2 and "yes" in text
    assert "<= 30 s" in text and "<= 8 s" in text and ">= 0.8" in text
    assert "XLA compile or cache load" in text and "2/2" in text
    assert s["warm_runs_that_missed_the_cache"] == [] and "WARNING" not in text


def test_bench_startup_flags_a_warm_run_that_compiled():
    raw = _fake_raw()
    raw["large_warm"]["timings"]["counts"] = {"cache_hits": 0, "cache_misses": 2}
    s = startup.summarize(raw)
    assert s["warm_runs_that_missed_the_cache"] == ["large_warm"]
    assert "WARNING: warm run(s) large_warm missed the compilation cache" in startup.format_table(s)


def test_bench_startup_table_without_large_or_timings():
    raw = _fake_raw()
    del raw["large_fill"], raw["large_warm"]
    raw["tiny_cold"]["timings"] = None
    for r in raw["tiny_warm"]:
        r["timings"] = None
    s = startup.summarize(raw)
    assert "large" not in s and s["tiny"]["breakdown_warm"] is None
    text = startup.format_table(s)
    assert "env-steps/s" not in text and "where the time goes" not in text


def test_bench_startup_arguments(tmp_path, capsys):
    a = startup.parse_args([])
    assert (a.episodes, a.duration, a.repeats, a.skip_large, a.json) == (1024, 1.0, 2, False, None)
    a = startup.parse_args(["--skip-large", "--repeats", "3", "--json", str(tmp_path / "r.json")])
    assert a.skip_large and a.repeats == 3
    for bad, msg in (
        (["--repeats", "0"], "--repeats: must be >= 1"),
        (["--episodes", "-5"], "--episodes: must be >= 1"),
        (["--duration", "nan"], "--duration: must be > 0"),
        (["--json", str(tmp_path / "no" / "r.json")], "does not exist"),
    ):
        with pytest.raises(SystemExit) as e:
            startup.parse_args(bad)
        assert e.value.code == 2
        assert msg in capsys.readouterr().err


def test_bench_startup_children_use_a_fresh_cache_and_valid_cli_options(tmp_path, monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/somewhere/else")
    env = startup.child_env(tmp_path)
    assert env[cache.CACHE_ENV].startswith(str(tmp_path))
    assert env["XDG_CACHE_HOME"].startswith(str(tmp_path))
    assert "JAX_COMPILATION_CACHE_DIR" not in env
    cmd = startup.simulate_cmd(8, 0.05, tmp_path / "o")
    assert cmd[:4] == [sys.executable, "-m", "nsi_jax.cli", "simulate"]
    args = cli.build_parser().parse_args(cmd[3:])  # the benchmark speaks the CLI's options
    assert (args.episodes, args.duration, args.no_progress, args.timings) == (8, 0.05, True, True)
    assert bench.BENCHMARKS["startup"] == "nsi_jax.benchmarks.startup"
