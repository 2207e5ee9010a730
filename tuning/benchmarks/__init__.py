"""tuning's benchmarks (``nsi-jax bench tune|grad|sweep``), each printing ratios measured in one
run: :mod:`~tuning.benchmarks.tune` (the gradient tuner against CMA-ES, random search and
finite differences), :mod:`~tuning.benchmarks.grad` (what one tuning gradient costs) and
:mod:`~tuning.benchmarks.sweep` (the held-out loss along a stiffness scale). No tuning code
imports them, and the tuning program-cache digest leaves this folder out."""
