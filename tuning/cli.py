"""The installed ``nsi-jax`` command: nsi_jax's commands plus ``tune`` and ``check``.

It lives here because ``tune`` and ``check`` need both packages and nsi_jax must never import
tuning: :data:`EXTENSION` is what tuning adds to :func:`nsi_jax.cli.main` (its commands, the
``bench tune|grad|sweep`` benchmarks, the export assessor that re-simulates a lossy conversion),
so ``python -m nsi_jax.cli`` keeps working without this package.

``nsi-jax tune --robot panda --out runs/panda`` tunes the default gains on the default scenario
(:data:`tuning.objective.DEFAULT_SPEC`) and writes ``gains.yaml``, ``metrics.json``,
``loss.png``, ``before_after.png`` and ``checkpoint.npz`` (:func:`tuning.run.tune_into` does the
same from Python).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from nsi_jax import cli as base
from nsi_jax.cli import caches, options
from nsi_jax.files.family_names import FAMILIES  # imports no jax: checks run before jax starts
from nsi_jax.runtime import distributed


def add_tune(sub) -> None:
    s = sub.add_parser(
        "tune",
        help="tune stiffness and damping by gradient on batched disturbance episodes",
        description="Tune the impedance gains by gradient through the simulated closed loop; "
        "writes gains.yaml, metrics.json, loss.png, before_after.png and checkpoint.npz to --out.",
    )
    s.add_argument("--robot", default="panda", help="built-in name or model path (panda)")
    s.add_argument("--out", required=True, help="output folder (new or empty; or --resume)")
    options.add_distributed_args(s)
    s.add_argument("--spec", default=None, help="EpisodeSpec YAML (default: the tuning scenario)")
    s.add_argument("--objective", default=None, help="objective weights YAML (defaults)")
    s.add_argument("--gains", default=None, help="start from these canonical gains (defaults)")
    s.add_argument("--steps", type=int, default=40, help="Adam steps (40)")
    s.add_argument("--batch", type=int, default=16, help="episodes per minibatch (16)")
    s.add_argument("--heldout", type=int, default=64, help="held-out episodes (64)")
    s.add_argument("--eval-every", type=int, default=10, help="steps between evaluations (10)")
    s.add_argument("--lr", type=float, default=0.5, help="peak learning rate in θ units (0.5)")
    s.add_argument("--duration", type=float, default=None, help="episode length [s] (spec's)")
    s.add_argument("--seed", type=int, default=0, help="minibatch seed (0; held-out: +1000003)")
    s.add_argument("--param", default="diagonal", help="diagonal | full")
    s.add_argument(
        "--for",
        "--family",
        dest="family",
        default=None,
        metavar="CONTROLLER",
        help="tune for the robot-side controller your robot runs: within its parameters and "
        "the limits it enforces, simulated with its law, so that `export --format "
        "CONTROLLER` writes the gains unchanged: franka_ros2 | crisp | "
        "cartesian_impedance_controller (default: nsi_jax's own law)",
    )
    s.add_argument(
        "--family-options",
        default=None,
        help="the family's law options as a YAML mapping, e.g. '{nullspace_projector: dynamic, "
        "max_delta_tau_Nm: 0.5}' (nsi_jax.files.families.OPTIONS; default: the package's defaults)",
    )
    s.add_argument(
        "--freeze",
        default="",
        help="comma-separated groups to keep fixed: task_stiffness, task_damping, "
        "null_stiffness, null_damping",
    )
    s.add_argument("--risk", default="mean", help="mean | cvar:ALPHA (mean of the worst ALPHA)")
    s.add_argument("--mode", default="reverse", help="gradient mode: reverse | forward")
    s.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.npz")
    s.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    s.add_argument("--no-cache", action="store_true", help="no caches (trace, compile anew)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_tune_command)


def _check_args(args) -> None:
    """Everything that needs no jax, before jax starts."""
    from nsi_jax.errors import ConfigError

    from .risk import parse_risk

    for name in ("steps", "batch", "heldout", "eval_every"):
        v = getattr(args, name)
        if v < 1:
            raise ConfigError(f"--{name.replace('_', '-')}: must be >= 1, got {v}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ConfigError(f"--lr: must be > 0, got {args.lr}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.param not in ("diagonal", "full"):
        raise ConfigError(f"--param: 'diagonal' or 'full', got {args.param!r}")
    family = getattr(args, "family", None)
    if family is not None and family not in FAMILIES:
        raise ConfigError(f"--for: unknown {family!r}; choose one of {list(FAMILIES)}")
    if family is not None and args.param != "diagonal":
        raise ConfigError(f"--param: --for {family} holds diagonal gains; use --param diagonal")
    _family_options_arg(args)
    if args.mode not in ("reverse", "forward"):
        raise ConfigError(f"--mode: 'reverse' or 'forward', got {args.mode!r}")
    try:
        parse_risk(args.risk)
    except ConfigError as e:
        raise ConfigError(f"--risk: {e}") from e
    groups = ("task_stiffness", "task_damping", "null_stiffness", "null_damping")
    frozen = [g.strip() for g in args.freeze.split(",") if g.strip()]
    unknown = [g for g in frozen if g not in groups]
    if unknown:
        raise ConfigError(f"--freeze: unknown group(s) {unknown}; groups: {list(groups)}")
    if set(frozen) == set(groups):
        raise ConfigError("--freeze: every group is frozen, nothing to tune; leave one free")
    for name in ("spec", "objective", "gains"):
        path = getattr(args, name)
        if path is not None and not Path(path).expanduser().is_file():
            raise ConfigError(f"--{name}: file '{path}' not found")
    out = Path(args.out).expanduser()
    dist = distributed.spec_from_args(args)  # several processes: only process 0 writes
    if args.resume:  # every process reads the checkpoint (a folder they all see)
        if dist is None and not (out / "checkpoint.npz").is_file():  # several: once joined
            raise ConfigError(
                f"--resume: no checkpoint at '{out / 'checkpoint.npz'}'; run without --resume"
            )
    elif dist is None or dist.process_id == 0:
        options.check_out_dir(out, args.overwrite, create=False)


def _family_options_arg(args) -> dict:
    """The mapping of ``--family-options`` (YAML text), {} when absent; needs --family."""
    import yaml

    from nsi_jax.errors import ConfigError
    from nsi_jax.runtime.config import safe_load

    text = getattr(args, "family_options", None)
    if text is None:
        return {}
    if getattr(args, "family", None) is None:
        raise ConfigError("--family-options: needs --for (the options are a controller's)")
    try:
        data = safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"--family-options: not YAML ({str(e).splitlines()[0]})") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"--family-options: expected a mapping like '{{key: value}}', got {text!r}"
        )
    return data


def _tune_command(args: argparse.Namespace) -> int:
    """``tune``; with several processes, process 0 then tells the others whether it wrote its
    outputs (they wait for it in :func:`nsi_jax.runtime.distributed.finish`)."""
    ok = False
    try:
        rc = _tune(args)
        ok = rc == 0
        return rc
    finally:
        if distributed.started() and distributed.is_writer():
            distributed.finish(ok)


def _tune(args: argparse.Namespace) -> int:
    _check_args(args)
    t_process = time.perf_counter()

    from . import run
    from .tuner import CHECKPOINT, TuneInterrupted

    out = Path(args.out).expanduser()
    dist, writer = _join_processes(args, out)
    cache_root = caches.setup_compilation_cache(not args.no_cache)
    hint = caches.warm_start("tune", args) if dist is None else None
    job, theta0 = _job(args)
    tuner = run.make_tuner(job)
    state = tuner.initial_state(theta0)
    ckpt = out / CHECKPOINT
    if args.resume:
        state = run.resume_state(tuner, state, ckpt)
    elif writer:
        options.check_out_dir(out, args.overwrite)
    print(_start_line(args, job, tuner, state, cache_root, dist), flush=True)
    try:
        state, timings = run.run_steps(tuner, state, ckpt, progress=not args.no_progress and writer)
    except TuneInterrupted as e:
        print(f"nsi-jax: {e}; resume with: nsi-jax {_resume_command(args)}", file=sys.stderr)
        return 130
    try:
        held = run.evaluate(tuner, theta0, state)
        if not writer:  # process 0 writes (then _tune_command tells us); we leave when it is done
            distributed.finish(True)
            return 0
        paths = run.write_outputs(out, job, tuner, state, held, timings, t_process)
        caches.remember_programs(hint)
        before, after = held.loss_before, held.loss_after
        print(
            f"held-out loss {before:.4g} -> {after:.4g} "
            f"({100 * (after - before) / before:+.0f} %), best at step "
            f"{state.best_step}; {time.perf_counter() - t_process:.0f} s; wrote {', '.join(paths)} "
            f"to {out}"
        )
        return 0
    except KeyboardInterrupt:  # in the final evaluations or while writing
        if not ckpt.is_file():
            raise
        print(
            f"nsi-jax: interrupted after the last step, before all outputs were written; the "
            f"checkpoint '{ckpt}' holds the finished run: write them with: nsi-jax "
            f"{_resume_command(args)}",
            file=sys.stderr,
        )
        return 130


def _join_processes(args: argparse.Namespace, out: Path):
    """With several processes, join them (before anything touches JAX; exit 2 if they do not
    join). Returns the processes' spec (None for one) and whether this process writes."""
    from .tuner import CHECKPOINT

    dist = distributed.spec_from_args(args)
    if dist is None:
        return None, True
    distributed.setup(dist, after_failure=lambda: _after_peer_failure(args, out))
    if args.resume:
        distributed.check_same_file(
            "--resume",
            out / CHECKPOINT,
            "--out must be a folder every process sees (a shared file system), or copy "
            "the checkpoint there",
        )
    return dist, distributed.is_writer()


def _job(args: argparse.Namespace):
    """The :class:`tuning.run.TuneJob` of the command line and its start θ (errors name the
    option)."""
    from nsi_jax.errors import ConfigError

    from . import objective as obj
    from .params import Parameterization
    from .run import TuneJob
    from .tuner import TuneSettings

    robot = options.load_robot(args.robot)
    spec = options.load_spec_arg(args, robot, obj.DEFAULT_SPEC)
    objective = obj.ObjectiveSpec()
    if args.objective is not None:
        try:
            objective = obj.ObjectiveSpec.from_yaml(args.objective)
        except ConfigError as e:
            raise ConfigError(f"--objective: {e}") from e
    frozen = tuple(g.strip() for g in args.freeze.split(",") if g.strip())
    family = getattr(args, "family", None)
    try:
        param = Parameterization.for_robot(robot, kind=args.param, freeze=frozen, family=family)
    except ConfigError as e:
        raise ConfigError(f"--param/--freeze: {e}") from e
    family_options = _resolved_family_options(args, family)
    start = _start_gains(args, robot, family)
    try:
        theta0 = param.init_theta(start)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e
    settings = TuneSettings(
        steps=args.steps,
        batch=args.batch,
        heldout=args.heldout,
        eval_every=args.eval_every,
        learning_rate=args.lr,
        seed=args.seed,
        mode=args.mode,
    )
    job = TuneJob(robot, spec, objective, param, settings, start, args.risk, family, family_options)
    return job, theta0


def _resolved_family_options(args: argparse.Namespace, family: str | None):
    """``--family-options`` resolved against the family's defaults (None without --for)."""
    if family is None:
        return None
    from nsi_jax.errors import ConfigError
    from nsi_jax.files import families

    try:
        return families.resolve_options(family, _family_options_arg(args))
    except ConfigError as e:
        raise ConfigError(f"--family-options: {e}") from e


def _start_gains(args: argparse.Namespace, robot, family: str | None):
    """The gains the tune starts from: ``--gains`` (converted to the family's law with --for),
    else the defaults (the family's own with --for)."""
    if family is None:
        return options.load_gains_arg(args, robot)
    from nsi_jax.files import families

    if args.gains is None:
        start = families.family_default_gains(family, robot)[0]
    else:
        start = _family_start(args.gains, robot, family)
    for issue in families.family_gains_check(family, start):
        print(f"nsi-jax: warning: --gains: {issue}; projected onto {family}", file=sys.stderr)
    return start


def _start_line(args: argparse.Namespace, job, tuner, state, cache_root, dist) -> str:
    """The line a tune starts with: what it tunes, how, on what."""
    import jax

    from . import objective as obj

    settings, family = job.settings, job.family
    remat = obj.reverse_remat(tuner.problem, settings.batch) if settings.mode == "reverse" else 0
    return (
        f"nsi-jax tune: robot={job.robot.name} param={args.param} "
        f"({job.param.num_params()} free) "
        + (f"family={family} " if family is not None else "")
        + f"risk={args.risk} steps={settings.steps} batch={settings.batch} "
        f"heldout={settings.heldout} horizon={job.spec.timing.duration_s:g} s "
        + (
            f"gradient=reverse (checkpoint per {remat}) "
            if settings.mode == "reverse"
            else "gradient=forward "
        )
        + f"devices={len(jax.devices())} cache={cache_root or 'off'}"
        + (f" process {jax.process_index()} of {jax.process_count()}" if dist else "")
        + (f" resuming at step {state.step}" if args.resume else "")
    )


def _after_peer_failure(args, out: Path) -> str:
    """What a tune whose peer stopped answering says after its line: how to go on."""
    from .tuner import CHECKPOINT

    if (out / CHECKPOINT).is_file():
        return (
            f"the checkpoint in '{out}' holds the last evaluated step: resume with: "
            f"nsi-jax {_resume_command(args)}"
        )
    return "no checkpoint was written yet: start it again"


def _family_start(path: str, robot, family: str):
    """Start gains for ``tune --for family --gains path``: gains of another law (e.g. a
    canonical tune) are converted as ``export`` converts them, and the tune refits the
    controller's parameters from that projection."""
    from nsi_jax import robot_formats
    from nsi_jax.errors import ConfigError
    from nsi_jax.files.gains_io import canonical_family, gains_from_dict, read_yaml

    try:
        data = read_yaml(path)
        gains = gains_from_dict(data, robot, source=path)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e
    meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
    src_family, src_options = canonical_family(meta)
    if src_family == family:
        return gains
    rsg, changes, _ = robot_formats.convert(
        gains, robot, family, source_family=src_family, source_options=src_options
    )
    print(
        f"nsi-jax: --gains: converted to {family} as `export` would ({len(changes)} change(s)); "
        "tuning from that projection",
        file=sys.stderr,
    )
    return rsg.gains


def _resume_command(args) -> str:
    """The command line that resumes this tune (the user's own, with --resume)."""
    argv = " ".join(sys.argv[1:]) if sys.argv[1:] else f"tune --out {args.out}"
    return argv if "--resume" in argv else argv + " --resume"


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
    from nsi_jax.errors import ConfigError

    from . import check as chk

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
    recorded = (src.provenance.get("heldout") or {}).get("after") or {}
    doc = {"file": str(src.path), "format": src.fmt, "law": law, "heldout": now}
    if recorded:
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
        doc["recorded"], doc["comparison"] = recorded, rows
    else:
        print("no figures recorded in the file (not from nsi-jax tune): held-out now:")
        print(report_table(now))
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


def report_table(summary) -> str:
    from .report import SUMMARY_ROWS, _fmt

    return "\n".join(
        f"{label:<34}{unit:<6}{_fmt(summary.get(k)):>11}" for k, label, unit in SUMMARY_ROWS
    )


def _commands(sub) -> None:
    add_tune(sub)
    add_check(sub)


EXTENSION = base.Extension(
    commands=_commands,
    benchmarks={
        "tune": "tuning.benchmarks.tune",
        "grad": "tuning.benchmarks.grad",
        "sweep": "tuning.benchmarks.sweep",
    },
    assessors=("tuning.check:conversion_cost",),
)
"""What tuning adds to nsi_jax's command line."""


def main(argv: Sequence[str] | None = None) -> int:
    """nsi_jax's :func:`~nsi_jax.cli.main` with :data:`EXTENSION`."""
    return base.main(argv, extensions=(EXTENSION,))


def run() -> None:
    """The ``nsi-jax`` console script: :func:`main`, then a fast exit
    (:func:`nsi_jax.cli.exit_now`: the interpreter's shutdown is skipped, ~0.4 s)."""
    base.exit_now(main())


if __name__ == "__main__":
    run()
