"""``nsi-jax simulate``: a batch of sampled disturbance episodes of the closed loop; a summary
table, and metrics.json, episodes.csv, envelope.png and by_body.png in ``--out``."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from nsi_jax.errors import ConfigError

from . import caches, options
from .output import Progress

if TYPE_CHECKING:
    from nsi_jax.runtime._timings import Phases


def add(sub) -> None:
    s = sub.add_parser(
        "simulate",
        help="batched disturbance episodes: summary table, metrics.json, episodes.csv, plots",
        description="Simulate a batch of sampled disturbance episodes of the closed loop and "
        "write metrics.json, episodes.csv, envelope.png and by_body.png to --out.",
    )
    options.add_robot_args(s)
    options.add_distributed_args(s)
    s.add_argument("--episodes", type=int, default=4096, help="number of episodes (4096)")
    s.add_argument(
        "--duration", type=float, default=None, help="episode length [s] (overrides the spec)"
    )
    s.add_argument("--gains", default=None, help="canonical gains YAML (default gains if absent)")
    s.add_argument("--spec", default=None, help="EpisodeSpec YAML (defaults if absent)")
    s.add_argument("--seed", type=int, default=0, help="PRNG seed of the episode sample (0)")
    s.add_argument("--out", required=True, help="output folder (new or empty)")
    s.add_argument("--chunk-size", type=int, default=256, help="episodes per compiled call (256)")
    s.add_argument(
        "--overwrite", action="store_true", help="allow a non-empty --out (replaces our files)"
    )
    s.add_argument("--no-cache", action="store_true", help="no caches (trace, compile anew)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument(
        "--timings",
        action="store_true",
        help="print phase times (import, load_robot, trace, lower, compile, simulate, write) "
        "as one JSON line on stderr",
    )
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nsi_jax.runtime._timings import Phases

    phases = Phases()
    try:
        return _run(args, phases)
    finally:
        phases.stop()


def _check_args(args: argparse.Namespace):
    """Checks that need no jax (a mistyped option fails in milliseconds); returns the output
    folder, the several-processes spec (or None) and whether this process writes."""
    if args.episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {args.episodes}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.chunk_size < 1:
        raise ConfigError(f"--chunk-size: must be >= 1, got {args.chunk_size}")
    out = Path(args.out).expanduser()
    from nsi_jax.runtime import distributed

    dist = distributed.spec_from_args(args)  # several processes: only process 0 writes
    writer = dist is None or dist.process_id == 0
    if writer:
        options.check_out_dir(out, args.overwrite, create=False)  # created once inputs are valid
    if args.spec is not None and not Path(args.spec).is_file():
        raise ConfigError(f"--spec: {Path(args.spec)}: file not found")
    if args.gains is not None and not Path(args.gains).expanduser().is_file():
        raise ConfigError(f"--gains: {Path(args.gains).expanduser()}: gains file not found")
    return out, dist, writer


def _run(args: argparse.Namespace, phases: Phases) -> int:
    out, dist, writer = _check_args(args)
    with phases("import"):
        import jax

        # before anything compiles, so every compile of this run can use (and fill) the cache
        cache = caches.setup_compilation_cache(not args.no_cache)
        # the start-up hints prefetch for one process (several load at their first call)
        hint = caches.warm_start("simulate", args) if dist is None else None
        from nsi_jax.files import report
        from nsi_jax.runtime import distributed
        from nsi_jax.simulation import engine
        from nsi_jax.simulation.episodes import EpisodeSpec
        from nsi_jax.simulation.metrics import aggregate
    if dist is not None:  # before anything touches JAX (exit 2 if the processes do not join)
        distributed.setup(dist)
        writer = distributed.is_writer()
    if args.timings:
        phases.listen_to_jax()
    with phases("load_robot"):
        robot = options.load_robot(args.robot)
    spec = options.load_spec_arg(args, robot, EpisodeSpec())
    gains = options.load_gains_arg(args, robot)
    if writer:
        options.check_out_dir(out, args.overwrite)
    print(
        f"nsi-jax simulate: robot={robot.name} episodes={args.episodes} "
        f"duration={spec.timing.duration_s:g} s ({spec.timing.steps} steps of "
        f"{spec.timing.control_dt_s * 1e3:g} ms) chunk={min(args.chunk_size, args.episodes)} "
        f"seed={args.seed} devices={len(jax.devices())} cache={cache or 'off'}"
        + (f" process {jax.process_index()} of {jax.process_count()}" if dist else ""),
        flush=True,
    )
    progress = Progress(args.episodes, enabled=not args.no_progress and writer)
    if writer:
        report.preload_plotting()  # the figures are drawn after the run
    t0 = time.perf_counter()
    try:
        with phases("simulate"):
            result = engine.simulate(
                robot,
                gains,
                spec,
                jax.random.key(args.seed),
                args.episodes,
                chunk_size=args.chunk_size,
                progress=progress,
            )
    finally:
        progress.close()
    wall = _wall_times(args.episodes, spec.timing.steps, time.perf_counter() - t0, progress)
    if not writer:  # process 0 writes; this one leaves when it is done
        distributed.finish(True)
        return 0
    print(report.summary_table(aggregate(result.metrics)))
    meta = _meta(args, robot, gains, spec, cache, wall)
    paths = _write(result, out, robot, meta, phases, several=dist is not None)
    caches.remember_programs(hint)
    steady = wall["env_steps_per_s_after_first_chunk"]
    rate = f", {steady:,.0f} env-steps/s after it" if steady else ""
    print(
        f"{wall['total']:.1f} s in all (first chunk incl. compile "
        f"{wall['first_chunk_incl_compile']:.1f} s{rate}); wrote {', '.join(paths)} to {out}"
    )
    if args.timings:
        print(phases.line(), file=sys.stderr)
    return 0


def _wall_times(episodes: int, steps: int, total_s: float, progress: Progress) -> dict:
    """Wall times of the run: all of it, the first chunk (with the compile), and the
    environment steps per second after the first chunk and overall."""
    import numpy as np

    first_s = progress.first_chunk_s or total_s
    rest_eps = episodes - progress.first_chunk_episodes
    steady = rest_eps * steps / (total_s - first_s) if rest_eps > 0 and total_s > first_s else None
    return {
        "total": total_s,
        "first_chunk_incl_compile": first_s,
        "env_steps_per_s_after_first_chunk": steady,
        "env_steps_per_s_overall": float(np.float64(episodes) * steps / total_s),
    }


def _meta(args: argparse.Namespace, robot, gains, spec, cache, wall: dict) -> dict:
    """metrics.json's ``meta``: the inputs, versions, devices and wall times of the run."""
    import jax

    from nsi_jax.files import report
    from nsi_jax.files.gains_io import gains_to_dict

    return {
        "robot": robot.name,
        "seed": args.seed,
        "episodes": args.episodes,
        "chunk_size": args.chunk_size,
        "gains_file": str(Path(args.gains).resolve()) if args.gains else None,
        "spec_file": str(Path(args.spec).resolve()) if args.spec else None,
        "gains": gains_to_dict(gains, robot),
        "spec": spec.to_dict(),
        "versions": report.versions(),
        "devices": [str(d) for d in jax.devices()],
        "processes": jax.process_count(),
        "compilation_cache": str(cache) if cache else None,
        "wall_times_s": wall,
    }


def _write(result, out: Path, robot, meta: dict, phases: Phases, several: bool) -> list[str]:
    """Write the outputs; with several processes, tell the others whether that worked (they
    wait for it, and fail if it failed)."""
    from nsi_jax.files import report
    from nsi_jax.runtime import distributed

    written = False
    try:
        with phases("write"):
            paths = report.write_outputs(result, out, robot, meta)
        written = True
    except OSError as e:
        raise ConfigError(f"--out: cannot write into '{out}': {e.strerror or e}") from e
    finally:
        if several:
            distributed.finish(written)
    return paths
