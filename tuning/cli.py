"""The installed ``nsi-jax`` command: nsi_jax's commands plus ``tune``.

It lives here because ``tune`` needs both packages and nsi_jax must never import tuning:
:func:`main` builds :func:`nsi_jax.cli.build_parser` and adds the ``tune`` sub-command, so
``python -m nsi_jax.cli`` keeps working without this package.

``nsi-jax tune --robot panda --out runs/panda`` tunes the default gains on the default scenario
(:data:`tuning.objective.DEFAULT_SPEC`) and writes ``gains.yaml`` (canonical format, provenance
in ``meta``), ``metrics.json`` (``heldout.before`` / ``heldout.after`` on the same episodes,
history, timings), ``loss.png``, ``before_after.png`` and ``checkpoint.npz``.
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
from nsi_jax import distributed

OUTPUTS = ("gains.yaml", "metrics.json", "loss.png", "before_after.png")
# nsi_jax.families.FAMILIES, spelled out so that argument checks run before jax is imported
FAMILIES = ("franka_ros2", "crisp", "cartesian_impedance_controller")


def add_tune(sub) -> None:
    s = sub.add_parser(
        "tune",
        help="tune stiffness and damping by gradient on batched disturbance episodes",
        description="Tune the impedance gains by gradient through the simulated closed loop; "
        "writes gains.yaml, metrics.json, loss.png, before_after.png and checkpoint.npz to --out.",
    )
    s.add_argument("--robot", default="panda", help="built-in name or model path (panda)")
    s.add_argument("--out", required=True, help="output folder (new or empty; or --resume)")
    base._add_distributed_args(s)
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
        "max_delta_tau_Nm: 0.5}' (nsi_jax.families.OPTIONS; default: the package's defaults)",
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
        base._check_out_dir(out, args.overwrite, create=False)


def _family_options_arg(args) -> dict:
    """The mapping of ``--family-options`` (YAML text), {} when absent; needs --family."""
    import yaml

    from nsi_jax.config import safe_load
    from nsi_jax.errors import ConfigError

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
    outputs (they wait for it in :func:`nsi_jax.distributed.finish`)."""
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

    import jax

    import nsi_jax
    from nsi_jax.errors import ConfigError
    from nsi_jax.gains_io import save_gains
    from nsi_jax.report import _jsonable, _write_text, versions

    from . import objective as obj
    from . import report
    from .params import Parameterization, at_bounds
    from .tuner import CHECKPOINT, TuneInterrupted, Tuner, TuneSettings

    out = Path(args.out).expanduser()
    dist, writer = distributed.spec_from_args(args), True
    if dist is not None:  # before anything touches JAX (exit 2 if the processes do not join)
        distributed.setup(dist, after_failure=lambda: _after_peer_failure(args, out))
        writer = distributed.is_writer()
        if args.resume:
            distributed.check_same_file(
                "--resume",
                out / CHECKPOINT,
                "--out must be a folder every process sees (a shared file system), or copy "
                "the checkpoint there",
            )
    cache_root = base.setup_compilation_cache(not args.no_cache)
    hint = base.warm_start("tune", args) if dist is None else None
    robot = base._load_robot(args.robot)
    spec = base.load_spec_arg(args, robot, obj.DEFAULT_SPEC)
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
    config, family_options = None, None
    if family is not None:
        from nsi_jax import families

        try:
            family_options = families.resolve_options(family, _family_options_arg(args))
        except ConfigError as e:
            raise ConfigError(f"--family-options: {e}") from e
        config = families.family_config(family, family_options)
    if family is not None and args.gains is None:
        start = families.family_default_gains(family, robot)[0]
    elif family is not None:
        start = _family_start(args.gains, robot, family)
    else:
        start = base.load_gains_arg(args, robot)
    if family is not None:
        for issue in families.family_gains_check(family, start):
            print(f"nsi-jax: warning: --gains: {issue}; projected onto {family}", file=sys.stderr)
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
    problem = obj.make_problem(robot, param, spec, objective, config=config, risk=args.risk)
    tuner = Tuner(problem, settings)
    state = tuner.initial_state(theta0)
    ckpt = out / CHECKPOINT
    if args.resume:
        import warnings

        from .tuner import DeviceCountWarning, fingerprint, load_checkpoint

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DeviceCountWarning)
            state = load_checkpoint(ckpt, state, fingerprint(problem, settings))
        for w in caught:
            if issubclass(w.category, DeviceCountWarning):
                print(f"nsi-jax: warning: {w.message}", file=sys.stderr)
            else:  # anything else as Python shows it
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    elif writer:
        base._check_out_dir(out, args.overwrite)

    print(
        f"nsi-jax tune: robot={robot.name} param={args.param} ({param.num_params()} free) "
        + (f"family={family} " if family is not None else "")
        + f"risk={args.risk} steps={settings.steps} batch={settings.batch} "
        f"heldout={settings.heldout} horizon={spec.timing.duration_s:g} s "
        + (
            f"gradient=reverse (checkpoint per {obj.reverse_remat(problem, settings.batch)}) "
            if settings.mode == "reverse"
            else "gradient=forward "
        )
        + f"devices={len(jax.devices())} cache={cache_root or 'off'}"
        + (f" process {jax.process_index()} of {jax.process_count()}" if dist else "")
        + (f" resuming at step {state.step}" if args.resume else ""),
        flush=True,
    )
    bar = _bar(settings.steps, state.step, enabled=not args.no_progress and writer)
    timings = {"first_step_incl_compile_s": None}

    def on_step(st, entry):
        if timings["first_step_incl_compile_s"] is None:
            timings["first_step_incl_compile_s"] = entry["wall_s"]
            bar.set_description("tuning")
        post = {"loss": f"{entry['loss']:.4g}" if entry["loss"] is not None else "nan"}
        if "heldout_loss" in entry:
            post["held-out"] = f"{entry['heldout_loss']:.4g}"
        bar.set_postfix(post, refresh=False)
        bar.update(1)

    from nsi_jax.report import preload_plotting

    preload_plotting()  # loss.png and before_after.png are drawn after the run
    try:
        state = tuner.run(state, checkpoint=ckpt, on_step=on_step)
    except TuneInterrupted as e:
        bar.close()
        print(f"nsi-jax: {e}; resume with: nsi-jax {_resume_command(args)}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    try:
        # held-out before (the start gains) and after (the best θ), same episodes
        loss_before, res_before = tuner.evaluate(theta0)
        loss_after, res_after = tuner.evaluate(state.best_theta)
        if not writer:  # process 0 writes (then _tune_command tells us); we leave when it is done
            distributed.finish(True)
            return 0
        before = report.summary(loss_before, res_before.metrics)
        after = report.summary(loss_after, res_after.metrics)
        print(report.table(before, after))
        tuned = tuner.gains(state.best_theta)
        on_bounds = at_bounds(param, state.best_theta)
        if on_bounds:
            print(
                "on a bound (the tune traded these away or wanted more than the bounds allow): "
                + "; ".join(on_bounds)
            )
        provenance = {
            "nsi_jax": nsi_jax.__version__,
            "tool": "nsi-jax tune",
            "seed": settings.seed,
            "heldout_seed": settings.heldout_seed,
            "settings": settings.to_dict(),
            "parameterization": {"kind": param.kind, "freeze": sorted(param.freeze)},
            **({"family": family, "family_options": family_options} if family is not None else {}),
            "risk": args.risk,
            "best_step": state.best_step,
            "spec": spec.to_dict(),
            "objective": objective.to_dict(),
            "heldout": {"before": before, "after": after},
            "at_bounds": on_bounds,
        }
        provenance = json.loads(json.dumps(_jsonable(provenance)))
        paths = []
        save_gains(out / "gains.yaml", tuned, robot, overwrite=True, meta=provenance)
        paths.append("gains.yaml")
        doc = {
            "heldout": {"before": before, "after": after},
            "best_step": state.best_step,
            "skipped_steps": state.skipped,
            "history": state.history,
            "settings": settings.to_dict(),
            "robot": robot.name,
            "versions": versions(),
            "devices": [str(d) for d in jax.devices()],
            "timings_s": {
                "process": time.perf_counter() - t_process,
                "tuning_loop": state.wall_s,
                **timings,
            },
        }
        _write_text(out / "metrics.json", json.dumps(_jsonable(doc), indent=2) + "\n")
        paths.append("metrics.json")
        report.save_png(report.loss_figure(state.history), out / "loss.png")
        report.save_png(
            report.before_after_figure(res_before, res_after, ("start gains", "tuned")),
            out / "before_after.png",
        )
        paths += ["loss.png", "before_after.png"]
        base.remember_programs(hint)
        print(
            f"held-out loss {loss_before:.4g} -> {loss_after:.4g} "
            f"({100 * (loss_after - loss_before) / loss_before:+.0f} %), best at step "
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
    from nsi_jax.gains_io import canonical_family, gains_from_dict, read_yaml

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


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit="step",
        desc="compiling + first step",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
    )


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
    base.setup_compilation_cache(not args.no_cache)
    hint = base.warm_start("check", args)
    robot = base._load_robot(args.robot)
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
        from nsi_jax.gains_io import _write_text_atomic
        from nsi_jax.report import _jsonable

        _write_text_atomic(
            Path(args.json).expanduser(), json.dumps(_jsonable(doc), indent=2) + "\n", False
        )
    base.remember_programs(hint)
    print(f"checked in {time.perf_counter() - t0:.0f} s")
    return 0


def report_table(summary) -> str:
    from .report import SUMMARY_ROWS, _fmt

    return "\n".join(
        f"{label:<34}{unit:<6}{_fmt(summary.get(k)):>11}" for k, label, unit in SUMMARY_ROWS
    )


def _extend(sub) -> None:
    add_tune(sub)
    add_check(sub)


def main(argv: Sequence[str] | None = None) -> int:
    base.BENCHMARKS.setdefault("tune", "tuning.benchmark")
    base.BENCHMARKS.setdefault("grad", "tuning.bench_grad")
    base.BENCHMARKS.setdefault("sweep", "tuning.sweep")
    from nsi_jax.robot_formats import commands

    if "tuning.check:conversion_cost" not in commands.ASSESSORS:
        commands.ASSESSORS.append("tuning.check:conversion_cost")
    return base.main(argv, extend=_extend)


def run() -> None:
    """The ``nsi-jax`` console script: :func:`main`, then a fast exit
    (:func:`nsi_jax.cli.exit_now`: the interpreter's shutdown is skipped, ~0.4 s)."""
    base.exit_now(main())


if __name__ == "__main__":
    run()
