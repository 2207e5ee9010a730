"""The null-space impedance law and its maths: the controller (``control``/``torque``), the
gains pytree, null-space bases and projectors, the damping design, rotations, linear algebra.
Imports :mod:`nsi_jax.plant` and :mod:`nsi_jax.runtime`.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__,
    ("controller", "damped_pinv", "damping", "gains", "linalg", "nullspace", "rotations", "sqrtm"),
)
