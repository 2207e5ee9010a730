"""The robot and its dynamics: loading MuJoCo models into a :class:`~nsi_jax.plant.robot.Robot`
(built-in arms and your own MJCF/URDF), the MJX terms M, J, g and C(q, q̇)·v the law reads,
the Cartesian target pose. Imports :mod:`nsi_jax.runtime`.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__, ("_mjx", "_mjx_autodiff", "dynamics", "physics", "robot", "robot_plant", "target")
)
