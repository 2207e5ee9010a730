"""nsi_jax's benchmarks (``nsi-jax bench NAME``, :data:`nsi_jax.cli.bench.BENCHMARKS`), each
printing ratios measured in one run, and what only they use (:mod:`~nsi_jax.benchmarks.cofactors`:
the cofactor basis computed other ways). No library code imports them, and the program-cache
digest leaves this folder out."""
