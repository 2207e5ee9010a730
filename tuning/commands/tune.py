"""``nsi-jax tune``: its options, their checks, the :class:`tuning.run.TuneJob` they describe,
and the command (join the processes, run the steps, write the outputs; resumable)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from nsi_jax.cli import caches, options
from nsi_jax.files.family_names import FAMILIES  # imports no jax: checks run before jax starts
from nsi_jax.runtime import distributed

from . import tune_job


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

    from ..risk import parse_risk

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
    tune_job.family_options_arg(args)  # a malformed mapping fails here, before jax starts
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

    from .. import run
    from ..tuner import CHECKPOINT, TuneInterrupted

    out = Path(args.out).expanduser()
    dist, writer = _join_processes(args, out)
    cache_root = caches.setup_compilation_cache(not args.no_cache)
    hint = caches.warm_start("tune", args) if dist is None else None
    job, theta0 = tune_job.job_from_args(args)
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
    from ..tuner import CHECKPOINT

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


def _start_line(args: argparse.Namespace, job, tuner, state, cache_root, dist) -> str:
    """The line a tune starts with: what it tunes, how, on what."""
    import jax

    from .. import objective as obj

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
    from ..tuner import CHECKPOINT

    if (out / CHECKPOINT).is_file():
        return (
            f"the checkpoint in '{out}' holds the last evaluated step: resume with: "
            f"nsi-jax {_resume_command(args)}"
        )
    return "no checkpoint was written yet: start it again"


def _resume_command(args) -> str:
    """The command line that resumes this tune (the user's own, with --resume)."""
    argv = " ".join(sys.argv[1:]) if sys.argv[1:] else f"tune --out {args.out}"
    return argv if "--resume" in argv else argv + " --resume"
