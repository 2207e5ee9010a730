"""nsi_jax: null-space Cartesian impedance control of redundant arms in JAX + MuJoCo MJX.

Importing this package adds ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` (unless
you set that flag yourself), because without it MJX on CPU is 100-600x slower, and asks XLA for
one CPU device per usable core (``--xla_force_host_platform_device_count``; set
``NSI_JAX_CPU_DEVICES`` to choose the count), over which the engine and the tuner shard their
episodes. Import nsi_jax before creating any jax array.

``import nsi_jax`` itself is cheap: it sets the flag and imports neither jax nor mujoco. The
re-exported names (``nsi_jax.Gains``, ``nsi_jax.load_robot``, ...) and the submodules
(``nsi_jax.simulation``, ...) are imported on first use (PEP 562), so the command line's ``--help``
and error paths start in milliseconds.

The package is layered; each layer imports only those above it in this list:

- ``runtime``: XLA flags, compiler options, caches, the serialized-program cache, devices and
  processes, atomic writes, typed YAML configuration;
- ``plant``: the robot model (MuJoCo/MJX), its dynamics terms, the Cartesian target;
- ``law``: the null-space impedance law and its maths (null-space bases, damping design,
  rotations, linear algebra), the gains;
- ``simulation``: episodes (scenario specs), the batched episode engine, metrics;
- ``files`` and ``robot_formats``: the canonical gains file, simulate's reports, the
  robot-side controller families and their YAML formats;
- ``identify``: payload, friction, damping, torque offset and delay fitted to a robot log;
- ``cli``: the command line (``tuning`` adds ``tune`` and ``check``);
  ``benchmarks``: the comparisons behind the README's figures.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .runtime._xla import ensure_cpu_devices as _ensure_cpu_devices
from .runtime._xla import ensure_flag as _ensure_flag

_ensure_flag()  # only touches os.environ; must stay before anything that may import jax
_ensure_cpu_devices()  # one CPU device per usable core ($NSI_JAX_CPU_DEVICES to choose)

from .errors import ConfigError as ConfigError  # noqa: E402
from .errors import NsiJaxError as NsiJaxError  # noqa: E402
from .errors import RobotFileNotFoundError as RobotFileNotFoundError  # noqa: E402
from .errors import RobotModelError as RobotModelError  # noqa: E402
from .runtime._xla import flag_state as flag_state  # noqa: E402  (light: no jax)

__version__ = "0.1.0"

# re-exported name -> the submodule that defines it (imported on first access)
_LAZY: dict[str, str] = {
    "ControllerConfig": "law.controller",
    "ControllerState": "law.controller",
    "control": "law.controller",
    "torque": "law.controller",
    "Gains": "law.gains",
    "Terms": "plant.dynamics",
    "make_state": "plant.dynamics",
    "terms": "plant.dynamics",
    "Robot": "plant.robot",
    "builtin_robots": "plant.robot",
    "load_robot": "plant.robot",
    "Target": "plant.target",
    "EpisodeSpec": "simulation.episodes",
    "simulate": "simulation.engine",
    "load_gains": "files.gains_io",
    "save_gains": "files.gains_io",
}

# the layers, reachable as attributes after a bare ``import nsi_jax``
# (``nsi_jax.simulation.engine.simulate``); each subpackage loads its modules on first access
_SUBMODULES = frozenset(
    {
        "benchmarks",
        "cli",
        "errors",
        "files",
        "identify",
        "law",
        "plant",
        "robot_formats",
        "runtime",
        "simulation",
    }
)

__all__ = [
    "ConfigError",
    "ControllerConfig",
    "ControllerState",
    "EpisodeSpec",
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
    "load_gains",
    "load_robot",
    "make_state",
    "save_gains",
    "simulate",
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
    from .files.gains_io import load_gains as load_gains
    from .files.gains_io import save_gains as save_gains
    from .law.controller import ControllerConfig as ControllerConfig
    from .law.controller import ControllerState as ControllerState
    from .law.controller import control as control
    from .law.controller import torque as torque
    from .law.gains import Gains as Gains
    from .plant.dynamics import Terms as Terms
    from .plant.dynamics import make_state as make_state
    from .plant.dynamics import terms as terms
    from .plant.robot import Robot as Robot
    from .plant.robot import builtin_robots as builtin_robots
    from .plant.robot import load_robot as load_robot
    from .plant.target import Target as Target
    from .simulation.engine import simulate as simulate
    from .simulation.episodes import EpisodeSpec as EpisodeSpec
