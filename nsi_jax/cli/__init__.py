"""The ``nsi-jax`` command line, in one place.

- :mod:`~nsi_jax.cli.parser`: the parser, :func:`main`, :func:`exit_now` and :class:`Extension`,
  the one way another package (``tuning``: ``tune``, ``check``, its benchmarks) adds to it.
- :mod:`~nsi_jax.cli.options`: options shared by several commands (robot, several processes,
  ROS names) and the checks and loads of ``--spec``, ``--gains``, ``--out``.
- :mod:`~nsi_jax.cli.caches`: the caches as commands use them, and the warm-start hint.
- :mod:`~nsi_jax.cli.output`: one-line errors, the progress bar.
- one module per command: :mod:`~nsi_jax.cli.info`, :mod:`~nsi_jax.cli.simulate`,
  :mod:`~nsi_jax.cli.bench`, :mod:`~nsi_jax.cli.export`, :mod:`~nsi_jax.cli.import_`,
  :mod:`~nsi_jax.cli.robot`.

``python -m nsi_jax.cli`` runs nsi_jax's commands alone. Importing this package imports no jax,
mujoco or numpy: the parser is built (and ``--help`` answers) before jax starts.
"""

from __future__ import annotations

from .parser import Extension, build_parser, exit_now, main, run

__all__ = ["Extension", "build_parser", "exit_now", "main", "run"]
