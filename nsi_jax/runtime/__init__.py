"""The runtime under everything: XLA flags and compiler options, the compilation caches and the
serialized-program cache, devices and processes (``jax.distributed``), atomic file writes,
typed YAML configuration. Imports nothing else of nsi_jax but :mod:`nsi_jax.errors`.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__,
    (
        "_timings",
        "_xla",
        "atomic",
        "cache",
        "config",
        "digests",
        "distributed",
        "jit",
        "prefetch",
        "program_cache",
        "program_file",
        "tree_data",
    ),
)
