"""The ``tune``, ``check`` and ``identify`` commands that tuning adds to ``nsi-jax``
(:mod:`tuning.cli`): one module each, holding its parser and its body. None is traced into a
program (the tuning source digest skips this folder).
"""
