"""``nsi-jax bench NAME [options]``: run a benchmark that prints ratios (its own options follow
its name). nsi_jax's benchmarks are :data:`BENCHMARKS`; an :class:`~nsi_jax.cli.Extension`
adds its own."""

from __future__ import annotations

import argparse
import functools
import importlib
from collections.abc import Mapping

BENCHMARKS = {
    "physics": "nsi_jax.benchmarks.physics",
    "nullspace": "nsi_jax.benchmarks.nullspace",
    "controller": "nsi_jax.benchmarks.controller",
    "sim": "nsi_jax.benchmarks.sim",
    "startup": "nsi_jax.benchmarks.startup",
}
"""benchmark name -> the module whose ``main(argv)`` runs it."""


def add(sub, benchmarks: Mapping[str, str]) -> None:
    """``bench`` over ``benchmarks`` (name -> module)."""
    s = sub.add_parser("bench", help="run a benchmark that prints ratios")
    s.add_argument("name", choices=sorted(benchmarks))
    s.add_argument("rest", nargs=argparse.REMAINDER, help="options passed to the benchmark")
    s.set_defaults(func=functools.partial(run, benchmarks=dict(benchmarks)))


def run(args: argparse.Namespace, benchmarks: Mapping[str, str] = BENCHMARKS) -> int:
    mod = importlib.import_module(benchmarks[args.name])
    return int(mod.main(args.rest) or 0)
