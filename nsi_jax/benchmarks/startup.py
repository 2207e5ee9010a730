"""Benchmark: start-up, compile and steady throughput of ``nsi-jax simulate`` as whole processes.

``nsi-jax bench startup [--episodes 1024] [--duration 1] [--repeats 2] [--skip-large]
[--json FILE] [--timeout 900]``

Every run is a separate process, ``python -m nsi_jax.cli simulate --robot panda ...
--no-progress --timings --out DIR``, timed by the wall clock from spawn to exit, with
``NSI_JAX_CACHE_DIR`` and ``XDG_CACHE_HOME`` pointing into one fresh temporary folder (so every
cache the command keeps starts empty, and the user's own cache is never touched):

1. tiny, cold: ``--episodes 8 --duration 0.05`` into the empty cache;
2. tiny, warm: the same command ``--repeats`` more times on the now filled cache (median);
3. large: ``--episodes N --duration T`` (1024 × 1 s) once to fill the cache for that size, then
   once warm; its whole-process throughput (episodes × steps ÷ process wall time) is compared
   with the in-process steady throughput of the same warm run (metrics.json's
   ``env_steps_per_s_after_first_chunk``: the chunks after the first, compile excluded), and
   the seconds the warm process spends besides simulating at that rate are printed (start-up,
   loading the programs, writing, exit: what the ratio charges, whatever the steady rate).

Prints the times next to each other with their ratios and the targets of issue 8 (tiny cold
≤ 30 s, tiny warm ≤ 8 s, whole process ≥ 0.8 × in-process steady), then where the tiny runs'
time goes (``simulate --timings``: import, load_robot, trace, lower, compile or cache load,
running, writing the four outputs). This module imports no jax; the children do the work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from nsi_jax.runtime._timings import parse_line
from nsi_jax.runtime.cache import CACHE_ENV

TINY = {"episodes": 8, "duration_s": 0.05}
TARGETS = {"tiny_cold_s": 30.0, "tiny_warm_s": 8.0, "whole_over_steady": 0.8}


class ChildFailed(RuntimeError):
    """A ``simulate`` child process failed or timed out; the message ends with its output."""


# ---------------------------------------------------------------------------------------------
# arguments


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="nsi-jax bench startup", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1024, help="episodes of the large run (1024)")
    p.add_argument(
        "--duration", type=float, default=1.0, help="episode length of the large run [s] (1)"
    )
    p.add_argument("--repeats", type=int, default=2, help="warm tiny runs, median (2)")
    p.add_argument("--skip-large", action="store_true", help="tiny cold and warm runs only")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results here")
    p.add_argument("--timeout", type=float, default=900.0, help="limit per process [s] (900)")
    a = p.parse_args(argv)
    for name in ("episodes", "repeats"):
        if getattr(a, name) < 1:
            p.error(f"--{name}: must be >= 1, got {getattr(a, name)}")
    for name in ("duration", "timeout"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f"--{name}: must be > 0 seconds, got {v}")
    if a.json is not None:
        parent = Path(a.json).expanduser().resolve().parent
        if not parent.is_dir():
            p.error(f"--json: folder '{parent}' does not exist; create it or choose another file")
    return a


# ---------------------------------------------------------------------------------------------
# running the children


def child_env(cache_root: Path) -> dict[str, str]:
    """This process's environment with every nsi_jax / jax cache pointed into ``cache_root``."""
    env = dict(os.environ)
    env[CACHE_ENV] = str(cache_root / "nsi_jax")
    env["XDG_CACHE_HOME"] = str(cache_root / "xdg")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def simulate_cmd(episodes: int, duration_s: float, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "nsi_jax.cli",
        "simulate",
        "--robot",
        "panda",
        "--episodes",
        str(episodes),
        "--duration",
        f"{duration_s:g}",
        "--no-progress",
        "--timings",
        "--out",
        str(out),
    ]


def run_simulate(
    episodes: int, duration_s: float, work: Path, env: dict[str, str], label: str, timeout: float
) -> dict[str, Any]:
    """One whole ``simulate`` process: wall time [s], its ``--timings`` record, its metrics."""
    out = work / f"out_{label}"
    cmd = simulate_cmd(episodes, duration_s, out)
    print(f"  {label}: {episodes} episodes x {duration_s:g} s ...", end="", flush=True)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        tail = (e.stderr or b"")[-2000:]
        tail = tail.decode(errors="replace") if isinstance(tail, bytes) else tail
        msg = f"{label}: no result within {timeout:g} s; output ends with:\n{tail}"
        raise ChildFailed(msg) from e
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-3000:]
        raise ChildFailed(f"{label}: exit status {proc.returncode}; output ends with:\n{tail}")
    print(f" {wall:.1f} s", flush=True)
    meta = json.loads((out / "metrics.json").read_text())["meta"]
    timing = meta["spec"]["timing"]
    return {
        "label": label,
        "episodes": episodes,
        "duration_s": duration_s,
        "steps": max(1, round(timing["duration_s"] / timing["control_dt_s"])),
        "wall_s": wall,
        "timings": parse_line(proc.stderr),
        "wall_times_s": meta.get("wall_times_s", {}),
        "versions": meta.get("versions", {}),
        "devices": meta.get("devices", []),
    }


def collect(a: argparse.Namespace) -> dict[str, Any]:
    """Run the children (cold tiny, warm tiny × repeats, large fill + warm)."""
    with tempfile.TemporaryDirectory(prefix="nsi_jax_bench_startup_") as tmp:
        work = Path(tmp)
        env = child_env(work / "cache")
        tiny = (TINY["episodes"], TINY["duration_s"], work, env)
        raw: dict[str, Any] = {"tiny_cold": run_simulate(*tiny, "tiny_cold", a.timeout)}
        raw["tiny_warm"] = [
            run_simulate(*tiny, f"tiny_warm{i + 1}", a.timeout) for i in range(a.repeats)
        ]
        if not a.skip_large:
            large = (a.episodes, a.duration, work, env)
            raw["large_fill"] = run_simulate(*large, "large_fill", a.timeout)
            raw["large_warm"] = run_simulate(*large, "large_warm", a.timeout)
    return raw


# ---------------------------------------------------------------------------------------------
# numbers -> summary -> table


def _breakdown(run: dict[str, Any]) -> dict[str, float] | None:
    """Seconds per phase of one run from its ``--timings`` record (None if it has none)."""
    t = run.get("timings")
    if not t:
        return None
    ph = t.get("phases_s", {})
    sim_jax = t.get("jax_by_phase_s", {}).get("simulate", {})
    sim = ph.get("simulate", 0.0)
    jax_in_sim = sum(sim_jax.get(k, 0.0) for k in ("trace", "lower", "compile"))
    named = sum(ph.values())
    return {
        "interpreter_and_exit": max(run["wall_s"] - t.get("total_s", 0.0), 0.0),
        "import": ph.get("import", 0.0),
        "load_robot": ph.get("load_robot", 0.0),
        "simulate": sim,
        "trace": sim_jax.get("trace", 0.0),
        "lower": sim_jax.get("lower", 0.0),
        "compile": sim_jax.get("compile", 0.0),
        "run": max(sim - jax_in_sim, 0.0),
        "write": ph.get("write", 0.0),
        "other": max(t.get("total_s", 0.0) - named, 0.0),
        "cache_hits": float(t.get("counts", {}).get("cache_hits", 0)),
        "cache_misses": float(t.get("counts", {}).get("cache_misses", 0)),
    }


def _misses(run: dict[str, Any]) -> int:
    """Persistent-cache misses of one run (0 without a ``--timings`` record)."""
    return int(((run.get("timings") or {}).get("counts") or {}).get("cache_misses", 0))


def _median_breakdown(runs: list[dict[str, Any]]) -> dict[str, float] | None:
    parts = [b for b in (_breakdown(r) for r in runs) if b is not None]
    if not parts:
        return None
    return {k: statistics.median(p[k] for p in parts) for k in parts[0]}


def summarize(raw: dict[str, Any]) -> dict[str, Any]:
    """Medians, throughputs, ratios and target checks from :func:`collect`'s raw runs."""
    cold = raw["tiny_cold"]["wall_s"]
    warm = statistics.median(r["wall_s"] for r in raw["tiny_warm"])
    s: dict[str, Any] = {
        "tiny": {
            "episodes": TINY["episodes"],
            "duration_s": TINY["duration_s"],
            "cold_s": cold,
            "warm_s": warm,
            "warm_runs_s": [r["wall_s"] for r in raw["tiny_warm"]],
            "warm_over_cold": warm / cold,
            "cold_ok": cold <= TARGETS["tiny_cold_s"],
            "warm_ok": warm <= TARGETS["tiny_warm_s"],
            "breakdown_cold": _breakdown(raw["tiny_cold"]),
            "breakdown_warm": _median_breakdown(raw["tiny_warm"]),
        },
        "targets": dict(TARGETS),
        # a warm run that compiled anew was not warm (e.g. the code changed between runs)
        "warm_runs_that_missed_the_cache": [
            r["label"] for r in [*raw["tiny_warm"], raw.get("large_warm")] if r and _misses(r)
        ],
        "versions": raw["tiny_cold"].get("versions", {}),
        "devices": raw["tiny_cold"].get("devices", []),
    }
    if "large_warm" in raw:
        lw = raw["large_warm"]
        whole = lw["episodes"] * lw["steps"] / lw["wall_s"]
        steady = lw["wall_times_s"].get("env_steps_per_s_after_first_chunk")
        ratio = whole / steady if steady else None
        # the seconds the process spends besides simulating at the steady rate: start-up,
        # loading the programs, writing the outputs, exit (what the ratio charges)
        fixed = lw["wall_s"] - lw["episodes"] * lw["steps"] / steady if steady else None
        s["large"] = {
            "episodes": lw["episodes"],
            "duration_s": lw["duration_s"],
            "fill_s": raw["large_fill"]["wall_s"],
            "warm_s": lw["wall_s"],
            "whole_env_steps_per_s": whole,
            "steady_env_steps_per_s": steady,
            "whole_over_steady": ratio,
            "fixed_s": fixed,
            "ok": ratio is not None and ratio >= TARGETS["whole_over_steady"],
        }
    return s


def _ok(flag: bool | None) -> str:
    return "-" if flag is None else ("yes" if flag else "NO")


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_table(s: dict[str, Any]) -> str:
    """The printed report of :func:`summarize`'s result."""
    t = s["tiny"]
    tiny = f"{t['episodes']} x {t['duration_s']:g} s"
    rows = [
        ("run (whole process, wall clock)", "value", "target", "met"),
        (f"tiny {tiny}, cold (empty cache)", f"{t['cold_s']:.1f} s", "<= 30 s", _ok(t["cold_ok"])),
        (
            f"tiny {tiny}, warm (median of {len(t['warm_runs_s'])})",
            f"{t['warm_s']:.1f} s",
            "<= 8 s",
            _ok(t["warm_ok"]),
        ),
        ("  warm / cold", f"{t['warm_over_cold']:.2f}", "", ""),
    ]
    if "large" in s:
        rows += _large_rows(s["large"])
    lines = _aligned(rows, ("<", ">", "<", "<"))
    cold_b, warm_b = t["breakdown_cold"], t["breakdown_warm"]
    if cold_b or warm_b:
        lines += ["", *_breakdown_lines(cold_b, warm_b)]
    missed = s.get("warm_runs_that_missed_the_cache") or []
    if missed:
        lines += [
            "",
            f"WARNING: warm run(s) {', '.join(missed)} missed the compilation cache (they "
            "compiled anew: did the code or the environment change between runs?); their "
            "figures are not warm ones.",
        ]
    v = s.get("versions", {})
    if v:
        devices = ", ".join(s.get("devices", [])) or "?"
        lines += [
            "",
            f"nsi_jax {v.get('nsi_jax', '?')}, jax {v.get('jax', '?')}, mujoco "
            f"{v.get('mujoco', '?')}, devices {devices}, {os.cpu_count()} CPUs",
        ]
    return "\n".join(lines)


def _large_rows(g: dict[str, Any]) -> list[tuple[str, ...]]:
    """The rows of the large warm run: whole process against in-process steady."""
    big = f"{g['episodes']} x {g['duration_s']:g} s"
    return [
        (f"{big}, first run (fills the cache)", f"{g['fill_s']:.1f} s", "", ""),
        (f"{big}, warm", f"{g['warm_s']:.1f} s", "", ""),
        (
            f"{big}, warm, whole process",
            f"{g['whole_env_steps_per_s']:,.0f} env-steps/s",
            "",
            "",
        ),
        (
            f"{big}, warm, in-process steady",
            f"{_num(g['steady_env_steps_per_s'], ',.0f')} env-steps/s",
            "",
            "",
        ),
        (
            "  whole process / in-process steady",
            _num(g["whole_over_steady"], ".2f"),
            ">= 0.8",
            _ok(g["ok"]),
        ),
        (
            "  not simulating: start-up, loading, writing, exit",
            f"{_num(g['fixed_s'], '.2f')} s",
            "",
            "",
        ),
    ]


def _breakdown_lines(cold_b, warm_b) -> list[str]:
    """Where the tiny run's time goes, cold and warm (``simulate --timings``)."""
    labels = (
        ("interpreter_and_exit", "interpreter start, CLI import, exit"),
        ("import", "import jax, mujoco, nsi_jax"),
        ("load_robot", "load_robot"),
        ("simulate", "engine.simulate"),
        ("trace", "  trace (Python -> jaxpr)"),
        ("lower", "  lower (jaxpr -> StableHLO)"),
        ("compile", "  XLA compile or cache load"),
        ("run", "  the rest (running)"),
        ("write", "write the 4 outputs"),
        ("other", "other (spec, gains, cache set-up, table)"),
    )
    rows = [("tiny run, where the time goes [s]", "cold", "warm")]
    for key, label in labels:
        rows.append(
            (
                label,
                _num(cold_b and cold_b[key], ".2f"),
                _num(warm_b and warm_b[key], ".2f"),
            )
        )
    hits = [
        f"{b['cache_hits']:.0f}/{b['cache_hits'] + b['cache_misses']:.0f}" if b else "-"
        for b in (cold_b, warm_b)
    ]
    rows.append(("persistent-cache hits / lookups", *hits))
    return _aligned(rows, ("<", ">", ">"))


def _aligned(rows: list[tuple[str, ...]], align: tuple[str, ...]) -> list[str]:
    w = [max(len(r[i]) for r in rows) for i in range(len(align))]
    out = []
    for j, r in enumerate(rows):
        cells = [f"{c:{a}{wi}}" for c, a, wi in zip(r, align, w, strict=True)]
        out.append("  ".join(cells).rstrip())
        if j == 0:
            out.append("-" * len(out[0]))
    return out


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    print(
        "nsi-jax bench startup: whole `nsi-jax simulate` processes, fresh cache folder "
        f"(tiny: {TINY['episodes']} x {TINY['duration_s']:g} s"
        + ("" if a.skip_large else f"; large: {a.episodes} x {a.duration:g} s")
        + ")",
        flush=True,
    )
    try:
        raw = collect(a)
    except ChildFailed as e:
        print(f"\nnsi-jax bench startup: {e}", file=sys.stderr)
        return 1
    summary = summarize(raw)
    print()
    print(format_table(summary))
    if a.json is not None:
        doc = {"summary": summary, "runs": raw}
        Path(a.json).expanduser().write_text(json.dumps(doc, indent=2) + "\n")
        print(f"\nwrote {a.json}")
    return 0
