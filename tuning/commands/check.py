"""``nsi-jax check``: its options and the command (re-simulate a gains file's held-out set with
the law the robot runs, compare with the figures recorded at tuning time, robustness margins)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from nsi_jax.cli import caches, options


def add_check(sub) -> None:
    s = sub.add_parser(
        "check",
        help="re-simulate a gains file with the law the robot runs; robustness margins",
        description="Load a canonical or robot-side gains file, re-simulate the held-out "
        "disturbance set of its tuning run with the law the robot will run, print the figures "
        "next to those recorded at tuning time (warning where they differ beyond sampling "
        "noise) and the robustness margins: the largest extra delay and payload at which no "
        "held-out episode diverges and the peak position error stays within --peak-limit-mm.",
    )
    s.add_argument("file", help="gains file (canonical gains.yaml or an exported robot file)")
    s.add_argument("--robot", default="panda", help="built-in name or model path (panda)")
    s.add_argument(
        "--format",
        default="canonical",
        help="canonical | franka_ros2 | crisp | cartesian_impedance_controller (canonical)",
    )
    s.add_argument("--episodes", type=int, default=None, help="held-out episodes (recorded)")
    s.add_argument("--seed", type=int, default=None, help="held-out seed (recorded)")
    s.add_argument("--peak-limit-mm", type=float, default=50.0, help="margin criterion (50)")
    s.add_argument("--max-extra-delay", type=int, default=20, help="delay search [steps] (20)")
    s.add_argument("--max-payload-kg", type=float, default=5.0, help="payload search [kg] (5)")
    s.add_argument("--no-margins", action="store_true", help="skip the robustness margins")
    s.add_argument("--json", default=None, help="also write the results to this JSON file")
    s.add_argument(
        "--record",
        action="store_true",
        help="store the margins in the canonical file's meta.margins (atomic rewrite; "
        "`nsi-jax export` then prints them in the robot file's header)",
    )
    s.add_argument("--no-cache", action="store_true", help="no caches (trace, compile anew)")
    s.set_defaults(func=_check)


def _check(args: argparse.Namespace) -> int:
    from .. import check as chk

    settings = _margin_settings(args)
    t0 = time.perf_counter()
    caches.setup_compilation_cache(not args.no_cache)
    hint = caches.warm_start("check", args)
    robot = options.load_robot(args.robot)
    src = chk.load_source(args.file, robot, args.format)
    ho = chk.heldout_setup(src.provenance, args.episodes, args.seed)
    law = src.family or "nsi_jax"
    print(
        f"nsi-jax check: {src.path} ({src.fmt}, law: {law}) robot={robot.name} "
        f"held-out {ho.episodes} episodes, seed {ho.seed}",
        flush=True,
    )
    now, res, losses = chk.evaluate(robot, src, ho)
    doc = {"file": str(src.path), "format": src.fmt, "law": law, "heldout": now}
    doc.update(_against_recorded(src, ho, now, res, losses))
    if not args.no_margins:
        m = chk.margins(robot, src, ho, settings)
        print(chk.margins_text(m))
        doc["margins"] = m
        if args.record:
            chk.record_margins(src, robot, m)
            print(f"recorded the margins in {src.path} (meta.margins)")
    if args.json is not None:
        from nsi_jax.files.report import jsonable
        from nsi_jax.runtime.atomic import write_text

        write_text(Path(args.json).expanduser(), json.dumps(jsonable(doc), indent=2) + "\n", False)
    caches.remember_programs(hint)
    print(f"checked in {time.perf_counter() - t0:.0f} s")
    return 0


def _margin_settings(args: argparse.Namespace):
    """The margin search of the command line; ConfigError for options that cannot work (before
    anything is loaded or compiled)."""
    from nsi_jax.errors import ConfigError

    from .. import check as chk

    if args.format not in chk.FORMATS:
        raise ConfigError(f"--format: unknown {args.format!r}; choose one of {list(chk.FORMATS)}")
    if not Path(args.file).expanduser().is_file():
        raise ConfigError(f"file '{args.file}' not found")
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {args.episodes}")
    settings = chk.MarginSettings(
        peak_limit_m=args.peak_limit_mm * 1e-3,
        max_extra_delay_steps=args.max_extra_delay,
        max_payload_kg=args.max_payload_kg,
    )
    if args.json is not None and Path(args.json).expanduser().exists():
        raise ConfigError(f"--json: '{args.json}' exists; choose a new file")
    if args.record and (args.format != "canonical" or args.no_margins):
        raise ConfigError(
            "--record: needs a canonical gains file and the margins (no --no-margins)"
        )
    return settings


def _against_recorded(src, ho, now, res, losses) -> dict:
    """Print the held-out figures now next to those recorded at tuning time (a warning where
    they differ beyond sampling noise), or alone when none are recorded; returns the JSON
    report's ``recorded`` and ``comparison`` ({} without recorded figures)."""
    from .. import check as chk

    recorded = (src.provenance.get("heldout") or {}).get("after") or {}
    if not recorded:
        print("no figures recorded in the file (not from nsi-jax tune): held-out now:")
        print(report_table(now))
        return {}
    rows = chk.compare(recorded, now, res.metrics, losses, ho.as_recorded)
    print(chk.compare_table(rows))
    differs = [r["key"] for r in rows if not r["ok"]]
    if differs:
        print(
            f"nsi-jax: warning: {', '.join(differs)} differ from the figures recorded at "
            "tuning time beyond sampling noise: the robot will not do what the tune "
            "measured (other law, spec or robot model?)",
            file=sys.stderr,
        )
    return {"recorded": recorded, "comparison": rows}


def report_table(summary) -> str:
    from ..report import SUMMARY_ROWS, _fmt

    return "\n".join(
        f"{label:<34}{unit:<6}{_fmt(summary.get(k)):>11}" for k, label, unit in SUMMARY_ROWS
    )
