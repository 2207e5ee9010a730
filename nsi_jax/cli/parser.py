"""The ``nsi-jax`` parser and its run: :func:`build_parser`, :func:`main`, :func:`exit_now`.

nsi_jax's own commands are ``info``, ``simulate``, ``bench``, ``export``, ``import`` and
``robot``; another package adds commands, benchmarks and export assessors with an
:class:`Extension` (the installed ``nsi-jax`` is :func:`tuning.cli.main`, which adds ``tune``
and ``check``: nsi_jax never imports tuning). Bad input exits with status 2 and ONE line
``nsi-jax: error: ...`` on stderr naming the field.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
from collections.abc import Callable, Mapping, Sequence

from . import bench, export, import_, info, options, robot, simulate
from .output import error_line, one_line


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: build_parser's cache key
class Extension:
    """What a package adds to the command line (the one way to add to it).

    Attributes:
      commands: ``commands(subparsers)`` adds sub-commands (each sets its ``func``).
      benchmarks: ``bench`` names -> the module whose ``main(argv)`` runs each.
      assessors: ``"module:function"`` names of ``f(meta, rsg, robot) -> list[str]`` that
        ``export`` calls to say what a lossy conversion costs.
    """

    commands: Callable[[argparse._SubParsersAction], None] | None = None
    benchmarks: Mapping[str, str] = dataclasses.field(default_factory=dict)
    assessors: tuple[str, ...] = ()


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``nsi-jax: error: ...``, exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"nsi-jax: error: {one_line(message)} (see '{self.prog} --help')\n")


@functools.lru_cache(maxsize=4)
def build_parser(extensions: tuple[Extension, ...] = ()) -> argparse.ArgumentParser:
    """The parser of nsi_jax's commands and those of ``extensions``. Built once per
    ``extensions`` (30 ms: in-process callers such as notebooks and tests run many commands);
    parsing leaves it unchanged."""
    p = _Parser(prog="nsi-jax", description="Null-space Cartesian impedance control in JAX + MJX.")
    sub = p.add_subparsers(dest="command", required=True)
    for ext in extensions:
        if ext.commands is not None:
            ext.commands(sub)
    info.add(sub)
    simulate.add(sub)
    benchmarks = dict(bench.BENCHMARKS)
    for ext in extensions:
        benchmarks.update(ext.benchmarks)
    bench.add(sub, benchmarks)
    export.add(sub, assessors=[a for ext in extensions for a in ext.assessors])
    import_.add(sub)
    robot.add(sub)
    for command in sub.choices.values():  # every command that takes --robot takes --ee ...
        opts = command._option_string_actions
        if "--robot" in opts and "--ee" not in opts:
            options.add_robot_args(command, default=None)
    return p


def main(argv: Sequence[str] | None = None, extensions: Sequence[Extension] = ()) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the command; returns the exit status
    (2 and one line on stderr for a user error)."""
    import nsi_jax  # noqa: F401  (sets the XLA flag before jax starts; imports no jax)
    from nsi_jax.errors import NsiJaxError
    from nsi_jax.runtime import distributed

    args = build_parser(tuple(extensions)).parse_args(argv)
    options.CLI_OPTIONS = options.robot_options(args)
    # several processes run the command again as a supervised child: only a real command line
    distributed.SUPERVISE["command_line"] = argv is None
    try:
        return int(args.func(args))
    except NsiJaxError as e:
        print(error_line(e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nsi-jax: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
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
        options.CLI_OPTIONS = {}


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
    (:mod:`nsi_jax.runtime.distributed`) instead of waiting at jax's shutdown barrier. The console
    script and ``python -m`` use it;
    ``main()`` itself returns as before (tests call it in-process).
    """
    import logging

    from nsi_jax.runtime import _xla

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


def run(extensions: Sequence[Extension] = ()) -> None:
    """A console script: :func:`main` on ``sys.argv``, then :func:`exit_now`."""
    exit_now(main(extensions=extensions))
