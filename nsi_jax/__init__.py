"""nsi_jax: null-space Cartesian impedance control of redundant arms in JAX + MuJoCo MJX.

Importing this package adds ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` (unless
you set that flag yourself), because without it MJX on CPU is 100-600x slower, and asks XLA for
one CPU device per usable core (``--xla_force_host_platform_device_count``; set
``NSI_JAX_CPU_DEVICES`` to choose the count), over which the engine and the tuner shard their
episodes. Import nsi_jax before creating any jax array.

``import nsi_jax`` itself is cheap: it sets the flag and imports neither jax nor mujoco. The
re-exported names (``nsi_jax.Gains``, ``nsi_jax.load_robot``, ...) and the submodules
(``nsi_jax.engine``, ...) are imported on first use (PEP 562), so the command line's ``--help``
and error paths start in milliseconds.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ._xla import ensure_cpu_devices as _ensure_cpu_devices
from ._xla import ensure_flag as _ensure_flag

_ensure_flag()  # only touches os.environ; must stay before anything that may import jax
_ensure_cpu_devices()  # one CPU device per usable core ($NSI_JAX_CPU_DEVICES to choose)

from ._xla import flag_state as flag_state  # noqa: E402  (light: no jax)
from .errors import ConfigError as ConfigError  # noqa: E402
from .errors import NsiJaxError as NsiJaxError  # noqa: E402
from .errors import RobotFileNotFoundError as RobotFileNotFoundError  # noqa: E402
from .errors import RobotModelError as RobotModelError  # noqa: E402

__version__ = "0.1.0"

# re-exported name -> the submodule that defines it (imported on first access)
_LAZY: dict[str, str] = {
    "ControllerConfig": "controller",
    "ControllerState": "controller",
    "control": "controller",
    "torque": "controller",
    "Terms": "dynamics",
    "make_state": "dynamics",
    "terms": "dynamics",
    "Gains": "gains",
    "Robot": "robot",
    "builtin_robots": "robot",
    "load_robot": "robot",
    "Target": "target",
}

# submodules reachable as attributes after a bare ``import nsi_jax`` (``nsi_jax.engine.simulate``)
_SUBMODULES = frozenset(
    {
        "benchmarks",
        "cache",
        "cli",
        "config",
        "controller",
        "damped_pinv",
        "damping",
        "dynamics",
        "engine",
        "episodes",
        "families",
        "gains",
        "gains_io",
        "linalg",
        "metrics",
        "nullspace",
        "physics",
        "program_cache",
        "report",
        "robot",
        "robot_formats",
        "rotations",
        "sim",
        "target",
    }
)

__all__ = [
    "ConfigError",
    "ControllerConfig",
    "ControllerState",
    "Gains",
    "NsiJaxError",
    "Robot",
    "RobotFileNotFoundError",
    "RobotModelError",
    "Target",
    "Terms",
    "builtin_robots",
    "control",
    "flag_state",
    "load_robot",
    "make_state",
    "terms",
    "torque",
]


def __getattr__(name: str) -> Any:
    """Import a re-exported name or a submodule on first access, then keep it as a global."""
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | _SUBMODULES)


if TYPE_CHECKING:  # what type checkers and IDEs see: the plain re-exports
    from .controller import ControllerConfig as ControllerConfig
    from .controller import ControllerState as ControllerState
    from .controller import control as control
    from .controller import torque as torque
    from .dynamics import Terms as Terms
    from .dynamics import make_state as make_state
    from .dynamics import terms as terms
    from .gains import Gains as Gains
    from .robot import Robot as Robot
    from .robot import builtin_robots as builtin_robots
    from .robot import load_robot as load_robot
    from .target import Target as Target
