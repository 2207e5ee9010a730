"""The ``nsi-jax`` command.

Sub-commands: ``info`` (versions, devices, XLA flag state, built-in robots), ``simulate``
(batched disturbance episodes: summary table, metrics.json, episodes.csv, plots) and
``bench <name>`` (benchmarks that print ratios), ``export`` / ``import`` (robot-side controller
YAML, :mod:`nsi_jax.robot_formats`); ``tune`` is added by :mod:`tuning.cli`.
Bad input exits with status 2 and ONE line ``nsi-jax: error: ...`` on stderr naming the field.

``simulate`` keeps its caches (XLA executables and serialized traced programs, see
:mod:`nsi_jax.cache`) in ``$NSI_JAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/nsi_jax``
(``~/.cache/nsi_jax``), so a second run with the same robot, spec and chunk size skips both
the Python tracing and the XLA compile; ``--no-cache`` turns them off.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import math
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from nsi_jax.robot_cli import add_robot_args, add_robot_command

if TYPE_CHECKING:
    from nsi_jax._timings import Phases

BENCHMARKS = {
    "physics": "nsi_jax.benchmarks.physics",
    "nullspace": "nsi_jax.benchmarks.nullspace",
    "controller": "nsi_jax.benchmarks.controller",
    "sim": "nsi_jax.benchmarks.sim",
    "startup": "nsi_jax.benchmarks.startup",
}

CACHE_ENV = "NSI_JAX_CACHE_DIR"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``nsi-jax: error: ...``, exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"nsi-jax: error: {_one_line(message)} (see '{self.prog} --help')\n")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _info(_args: argparse.Namespace) -> int:
    import jax
    import jaxlib
    import mujoco
    import numpy as np

    import nsi_jax
    from nsi_jax import _xla

    state = nsi_jax.flag_state()
    print(f"nsi_jax     {nsi_jax.__version__}")
    print(f"python      {sys.version.split()[0]}")
    print(f"jax         {jax.__version__} (jaxlib {jaxlib.__version__})")
    print(f"mujoco      {mujoco.__version__} (mjx {mujoco.__version__})")
    print(f"numpy       {np.__version__}")
    print(f"devices     {', '.join(str(d) for d in jax.devices())}")
    print(f"CPU devices {jax.local_device_count('cpu')} ({_xla.devices_state()['source']})")
    flag = "in effect" if state["in_effect"] else "NOT in effect"
    print(f"XLA flag    --xla_cpu_use_fusion_emitters=false {flag} ({state['action']})")
    print(f"XLA_FLAGS   {state['XLA_FLAGS'] or '(empty)'}")
    print("robots:")
    for name in nsi_jax.builtin_robots():
        r = nsi_jax.load_robot(name)
        desc = r.metadata.get("description", "")
        print(f"  {name:<10} n={r.n} r={r.r} ee_site={r.ee_site!r}  {desc}")
    return 0


def default_cache_dir() -> Path:
    """The cache root (see :mod:`nsi_jax.cache`)."""
    from nsi_jax.cache import default_cache_dir as root

    return root()


def setup_compilation_cache(enabled: bool = True) -> Path | None:
    """Turn on (or off) both caches of :mod:`nsi_jax.cache`: XLA executables and serialized
    programs. Returns the cache root in use, or None."""
    from nsi_jax import cache

    if not enabled:
        cache.disable()
        return None
    return cache.enable()


# options that change no compiled program: left out of the warm-start hint
_NOT_IN_PROGRAMS = frozenset(
    {"out", "overwrite", "no_progress", "timings", "seed", "resume", "json", "record"}
)


def program_hint(command: str, args: argparse.Namespace) -> dict:
    """The command line as the name of its compiled programs (see :func:`warm_start`)."""
    plain = (str, int, float, bool, type(None), list, tuple)
    opts = {k: v for k, v in sorted(vars(args).items()) if isinstance(v, plain)}
    return {"command": command, **{k: v for k, v in opts.items() if k not in _NOT_IN_PROGRAMS}}


def warm_start(command: str, args: argparse.Namespace) -> dict | None:
    """Start loading, in background threads, the compiled programs that the last run of the
    same command line used (:func:`nsi_jax.program_cache.prefetch`): they load while this run
    still imports, reads its robot and samples episodes. Each program's first call checks its
    own key, so a stale hint costs some background work, never a wrong program. Call it after
    :func:`setup_compilation_cache` (the background compiles read JAX's cache too). Returns the
    hint to pass to :func:`remember_programs` at the end (None when the caches are off)."""
    from nsi_jax import cache, program_cache

    folder = cache.program_dir()
    if folder is None:
        return None
    hint = program_hint(command, args)
    program_cache.prefetch(program_cache.recall(folder, hint))
    return hint


def remember_programs(hint: dict | None) -> None:
    """Record the programs this run used under ``hint`` (from :func:`warm_start`)."""
    if hint is None:
        return
    from nsi_jax import cache, program_cache

    program_cache.remember(cache.program_dir(), hint)


def _load_robot(name: str, **options):
    """load_robot, cached per (name, options) in this process (compiled functions are cached
    per Robot). Without ``options``, the robot options (``--ee``, ``--joints``, ...) of the
    command line being run (see :mod:`nsi_jax.robot_cli`)."""
    from nsi_jax import robot_cli

    return robot_cli.load_robot_cached(name, **(options or robot_cli.CLI_OPTIONS))


def load_spec_arg(args: argparse.Namespace, robot, default):
    """The episode spec of ``--spec`` (or ``default``) with ``--duration`` applied, its push
    bodies checked on ``robot``; errors name the option."""
    from nsi_jax.episodes import EpisodeSpec, push_body_ids
    from nsi_jax.errors import ConfigError

    spec = default
    if args.spec is not None:
        try:
            spec = EpisodeSpec.from_yaml(args.spec)
        except ConfigError as e:
            raise ConfigError(f"--spec: {e}") from e
    if args.duration is not None:
        spec = spec.replace(timing=dataclasses.replace(spec.timing, duration_s=args.duration))
    try:
        push_body_ids(robot, spec)
    except ConfigError as e:
        where = f"{args.spec}: " if args.spec else ""
        raise ConfigError(f"--spec: {where}{e}") from e
    return spec


def load_gains_arg(args: argparse.Namespace, robot):
    """The canonical gains file of ``--gains``, or the default gains."""
    import nsi_jax
    from nsi_jax.errors import ConfigError
    from nsi_jax.gains_io import load_gains

    if args.gains is None:
        return nsi_jax.Gains.default(robot)
    try:
        return load_gains(args.gains, robot)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e


def _check_out_dir(out: Path, overwrite: bool, create: bool = True) -> None:
    """Refuse a file or a non-empty folder (unless ``overwrite``); then create ``out``."""
    from nsi_jax.errors import ConfigError

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: '{out}' exists and is not a folder; choose a folder path")
    if out.is_dir() and not overwrite:
        entries = sorted(p.name for p in out.iterdir())
        if entries:
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            raise ConfigError(
                f"--out: folder '{out}' is not empty ({shown}); choose a new folder, or pass "
                "--overwrite to replace nsi-jax's output files in it"
            )
    if not create:
        return
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out: cannot create folder '{out}': {e.strerror or e}") from e
    if not os.access(out, os.W_OK):
        raise ConfigError(f"--out: folder '{out}' is not writable")


class _Progress:
    """tqdm bar over episodes; says "compiling" (refreshing its clock) until the first chunk.

    Disabled, it only records the first chunk's time (and tqdm is not imported)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                unit="ep",
                desc="compiling + first chunk",
                file=sys.stderr,
                dynamic_ncols=True,
            )
        self.t0 = time.perf_counter()
        self.first_chunk_s: float | None = None
        self.first_chunk_episodes = 0
        self._done = threading.Event()
        self._thread = None
        if enabled and sys.stderr.isatty():  # keep the clock running while XLA compiles
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def _tick(self) -> None:
        while not self._done.wait(0.5):
            self.bar.refresh()

    def __call__(self, done: int, total: int) -> None:
        if self.first_chunk_s is None:
            self.first_chunk_s = time.perf_counter() - self.t0
            self.first_chunk_episodes = done
            self._done.set()
            if self.bar is not None:
                self.bar.set_description("simulating")
        if self.bar is not None:
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
        if self.bar is not None:
            self.bar.close()


def _simulate(args: argparse.Namespace) -> int:
    from nsi_jax._timings import Phases

    phases = Phases()
    try:
        return _run_simulate(args, phases)
    finally:
        phases.stop()


def _run_simulate(args: argparse.Namespace, phases: Phases) -> int:
    from nsi_jax.errors import ConfigError

    # checks that need no jax first: a mistyped option fails in milliseconds
    if args.episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {args.episodes}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.chunk_size < 1:
        raise ConfigError(f"--chunk-size: must be >= 1, got {args.chunk_size}")
    out = Path(args.out).expanduser()
    from nsi_jax import distributed

    dist = distributed.spec_from_args(args)  # several processes: only process 0 writes
    writer = dist is None or dist.process_id == 0
    if writer:
        _check_out_dir(out, args.overwrite, create=False)  # created once the inputs are valid
    if args.spec is not None and not Path(args.spec).is_file():
        raise ConfigError(f"--spec: {Path(args.spec)}: file not found")
    if args.gains is not None and not Path(args.gains).expanduser().is_file():
        raise ConfigError(f"--gains: {Path(args.gains).expanduser()}: gains file not found")
    with phases("import"):
        import jax
        import numpy as np

        # before anything compiles, so every compile of this run can use (and fill) the cache
        cache = setup_compilation_cache(not args.no_cache)
        # the start-up hints prefetch for one process (several load at their first call)
        hint = warm_start("simulate", args) if dist is None else None
        from nsi_jax import engine, report
        from nsi_jax.episodes import EpisodeSpec
        from nsi_jax.gains_io import gains_to_dict
        from nsi_jax.metrics import aggregate
    if dist is not None:  # before anything touches JAX (exit 2 if the processes do not join)
        distributed.setup(dist)
        writer = distributed.is_writer()
    if args.timings:
        phases.listen_to_jax()
    with phases("load_robot"):
        robot = _load_robot(args.robot)
    spec = load_spec_arg(args, robot, EpisodeSpec())
    gains = load_gains_arg(args, robot)
    if writer:
        _check_out_dir(out, args.overwrite)

    steps = spec.timing.steps
    print(
        f"nsi-jax simulate: robot={robot.name} episodes={args.episodes} "
        f"duration={spec.timing.duration_s:g} s ({steps} steps of "
        f"{spec.timing.control_dt_s * 1e3:g} ms) chunk={min(args.chunk_size, args.episodes)} "
        f"seed={args.seed} devices={len(jax.devices())} cache={cache or 'off'}"
        + (f" process {jax.process_index()} of {jax.process_count()}" if dist else ""),
        flush=True,
    )
    progress = _Progress(args.episodes, enabled=not args.no_progress and writer)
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
    total_s = time.perf_counter() - t0
    first_s = progress.first_chunk_s or total_s
    rest_eps = args.episodes - progress.first_chunk_episodes
    steady = rest_eps * steps / (total_s - first_s) if rest_eps > 0 and total_s > first_s else None
    if not writer:  # process 0 writes; this one leaves when it is done
        distributed.finish(True)
        return 0
    agg = aggregate(result.metrics)
    print(report.summary_table(agg))
    meta = {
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
        "wall_times_s": {
            "total": total_s,
            "first_chunk_incl_compile": first_s,
            "env_steps_per_s_after_first_chunk": steady,
            "env_steps_per_s_overall": float(np.float64(args.episodes) * steps / total_s),
        },
    }
    written = False
    try:
        with phases("write"):
            paths = report.write_outputs(result, out, robot, meta)
        written = True
    except OSError as e:
        raise ConfigError(f"--out: cannot write into '{out}': {e.strerror or e}") from e
    finally:
        if dist is not None:  # the other processes wait for this (and fail if it failed)
            distributed.finish(written)
    remember_programs(hint)
    rate = f", {steady:,.0f} env-steps/s after it" if steady else ""
    print(
        f"{total_s:.1f} s in all (first chunk incl. compile {first_s:.1f} s{rate}); "
        f"wrote {', '.join(paths)} to {out}"
    )
    if args.timings:
        print(phases.line(), file=sys.stderr)
    return 0


def _bench(args: argparse.Namespace) -> int:
    mod = importlib.import_module(BENCHMARKS[args.name])
    return int(mod.main(args.rest) or 0)


ROBOT_FORMATS = ("franka_ros2", "crisp", "cartesian_impedance_controller")


def _export(args: argparse.Namespace) -> int:
    from nsi_jax.robot_formats.commands import run_export

    return run_export(args, _load_robot)


def _import(args: argparse.Namespace) -> int:
    from nsi_jax.robot_formats.commands import run_import

    return run_import(args, _load_robot)


def _add_robot_file_commands(sub) -> None:
    """``export`` and ``import`` (robot-side controller YAML; nsi_jax.robot_formats)."""
    s = sub.add_parser(
        "export",
        help="write canonical gains as a robot-side controller's ROS 2 parameter YAML",
        description="Convert canonical gains to the ros__parameters YAML of a robot-side "
        "controller; what the target cannot hold exactly is listed in the header and on stderr.",
    )
    s.add_argument("gains", help="canonical gains YAML (nsi_jax_gains: 1)")
    s.add_argument("--format", required=True, choices=ROBOT_FORMATS, help="target controller")
    s.add_argument("-o", "--output", required=True, help="file to write (new, or --force)")
    s.add_argument("--robot", default=None, help="robot (default: the gains file's robot)")
    s.add_argument("--controller-name", default=None, help="the <name> of <name>: ros__parameters")
    s.add_argument("--strict", action="store_true", help="refuse if anything would change")
    s.add_argument("--clip", action="store_true", help="clamp out-of-range values (listed)")
    s.add_argument("--force", action="store_true", help="replace an existing output file")
    s.add_argument(
        "--no-simulate",
        action="store_true",
        help="do not re-simulate a lossy conversion on the tune's held-out set",
    )
    _add_ros_name_args(s)
    s.set_defaults(func=_export)
    s = sub.add_parser(
        "import",
        help="read a robot-side controller's YAML back into canonical gains",
        description="Read the gains of a robot-side controller's ros__parameters YAML into a "
        "canonical gains file (the family, options and parameters are kept in meta.robot_side).",
    )
    s.add_argument("file", help="robot-side ROS 2 parameter YAML")
    s.add_argument("--format", required=True, choices=ROBOT_FORMATS, help="its controller")
    s.add_argument("-o", "--output", required=True, help="canonical gains YAML to write")
    s.add_argument("--robot", default="panda", help="robot the gains are for (panda)")
    s.add_argument("--controller-name", default=None, help="which <name> entry to read")
    s.add_argument("--force", action="store_true", help="replace an existing output file")
    _add_ros_name_args(s)
    s.set_defaults(func=_import)


def _add_ros_name_args(s) -> None:
    """--joint-names / --joint-prefix / --ee-frame: the robot's names on the ROS side."""
    g = s.add_mutually_exclusive_group()
    g.add_argument(
        "--joint-names",
        nargs="+",
        default=None,
        metavar="NAME",
        help="the arm joints' ROS names, in the robot's joint order (default: robot.yaml "
        "ros_joint_names, else the MJCF's)",
    )
    g.add_argument(
        "--joint-prefix",
        default=None,
        metavar="PREFIX",
        help="ROS joint names <PREFIX>joint1..n (e.g. fr3_)",
    )
    s.add_argument(
        "--ee-frame",
        default=None,
        metavar="FRAME",
        help="the end-effector frame's ROS name (default: robot.yaml ros_ee_frame)",
    )


def _add_distributed_args(parser) -> None:
    """--coordinator, --num-processes, --process-id, --distributed-timeout (imports no jax)."""
    from nsi_jax.distributed import add_cli_args

    add_cli_args(parser)


@functools.lru_cache(maxsize=4)
def build_parser(extend=None) -> argparse.ArgumentParser:
    """The parser of the nsi_jax commands; ``extend(subparsers)`` adds more (the installed
    ``nsi-jax`` command is :func:`tuning.cli.main`, which adds ``tune``: nsi_jax never
    imports tuning). Built once per ``extend`` (30 ms: in-process callers such as notebooks
    and tests run many commands); parsing leaves it unchanged."""
    p = _Parser(prog="nsi-jax", description="Null-space Cartesian impedance control in JAX + MJX.")
    sub = p.add_subparsers(dest="command", required=True)
    if extend is not None:
        extend(sub)
    s = sub.add_parser("info", help="versions, devices, XLA flag state, built-in robots")
    s.set_defaults(func=_info)
    s = sub.add_parser(
        "simulate",
        help="batched disturbance episodes: summary table, metrics.json, episodes.csv, plots",
        description="Simulate a batch of sampled disturbance episodes of the closed loop and "
        "write metrics.json, episodes.csv, envelope.png and by_body.png to --out.",
    )
    add_robot_args(s)
    _add_distributed_args(s)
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
    s.set_defaults(func=_simulate)
    s = sub.add_parser("bench", help="run a benchmark that prints ratios")
    s.add_argument("name", choices=sorted(BENCHMARKS))
    s.add_argument("rest", nargs=argparse.REMAINDER, help="options passed to the benchmark")
    s.set_defaults(func=_bench)
    _add_robot_file_commands(sub)
    add_robot_command(sub)
    for command in sub.choices.values():  # every command that takes --robot takes --ee ...
        opts = command._option_string_actions
        if "--robot" in opts and "--ee" not in opts:
            add_robot_args(command, default=None)
    return p


def main(argv: Sequence[str] | None = None, extend=None) -> int:
    import nsi_jax  # noqa: F401  (sets the XLA flag before jax starts; imports no jax)
    from nsi_jax import robot_cli
    from nsi_jax.errors import NsiJaxError

    args = build_parser(extend).parse_args(argv)
    robot_cli.CLI_OPTIONS = robot_cli.robot_options(args)
    from nsi_jax import distributed

    # several processes run the command again as a supervised child: only a real command line
    distributed.SUPERVISE["command_line"] = argv is None
    try:
        return int(args.func(args))
    except NsiJaxError as e:
        print(f"nsi-jax: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nsi-jax: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        from nsi_jax import distributed

        if not distributed.started():
            raise
        # several processes: a collective that lost its peer waits for the coordination
        # service's verdict (the supervising parent then names the peer); anything else is
        # shown, and the process leaves at once (exit_now) so the others notice
        distributed.wait_if_peer_lost(e)
        import traceback

        traceback.print_exc()
        return 1
    finally:
        robot_cli.CLI_OPTIONS = {}


def exit_now(code: int) -> None:
    """End this command-line process with ``code``, skipping the interpreter's shutdown.

    Everything a command writes is written (atomically) and closed before ``main`` returns;
    what the normal shutdown adds after that is tearing down jax's backends and caches and
    freeing every module's objects, about 0.4 s on a 2-core machine (measured: a process that
    imports jax and runs one op took 3.21 s with it, 2.67 s without). This drains jax's pending
    effects, flushes the logging handlers and both output streams, and leaves with
    ``os._exit``. A process that joined ``jax.distributed`` and succeeded exits normally
    instead (jax shuts the distributed client down at exit, waiting for every process); one
    that failed leaves at once, so the others see it gone within the heartbeat time-out
    (:mod:`nsi_jax.distributed`) instead of waiting at jax's shutdown barrier. The console
    script and ``python -m`` use it;
    ``main()`` itself returns as before (tests call it in-process).
    """
    import logging

    from nsi_jax import _xla

    if "jax" in sys.modules:
        from jax._src import distributed as jax_distributed

        if jax_distributed.global_state.client is not None and code == 0:
            sys.exit(code)  # every process reached the end: jax's shutdown barrier passes
        if _xla.backend_initialized():
            import jax

            jax.effects_barrier()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or broken pipe: nothing more can be written
            pass
    os._exit(code)


def run() -> None:
    """Entry point of ``python -m nsi_jax.cli``: :func:`main`, then :func:`exit_now`."""
    exit_now(main())


if __name__ == "__main__":
    run()
