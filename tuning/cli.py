"""The installed ``nsi-jax`` command: nsi_jax's commands plus ``tune``, ``check`` and
``identify``.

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

from collections.abc import Sequence

from nsi_jax import cli as base

from .commands import check, identify, tune


def _commands(sub) -> None:
    tune.add_tune(sub)
    check.add_check(sub)
    identify.add_identify(sub)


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
