"""Gain tuning built on nsi_jax: parameters θ ⇄ Gains, hand-written Adam, risk over episodes.

``tuning`` imports ``nsi_jax`` (first, so that its XLA flag is set before any jax array exists);
``nsi_jax`` never imports ``tuning``. Like ``nsi_jax``, ``import tuning`` is cheap: the names
below are imported on first use (PEP 562). ``tuning.risk`` (``parse_risk``) imports no jax until
``aggregate`` is called, so a command line can validate ``--risk`` before jax starts.

``tuning.adam`` is the module; the optimizer is ``tuning.adam.adam`` (``from tuning.adam import
adam``). The function is deliberately not re-exported as ``tuning.adam``: Python rebinds a
package attribute to the submodule whenever that submodule is first imported, so the name
would flip between function and module depending on import order.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import nsi_jax as _nsi_jax  # noqa: F401  (sets the XLA CPU flag; imports no jax)

# re-exported name -> the submodule that defines it (imported on first access)
_LAZY: dict[str, str] = {
    "AdamState": "adam",
    "Optimizer": "adam",
    "apply_updates": "adam",
    "clip_by_global_norm": "adam",
    "constant": "adam",
    "cosine_decay": "adam",
    "global_norm": "adam",
    "warmup_cosine": "adam",
    "DEFAULT_BOUNDS": "params",
    "DEFAULT_DAMPING_RATIO": "params",
    "GROUPS": "params",
    "KINDS": "params",
    "Parameterization": "params",
    "Theta": "params",
    "Risk": "risk",
    "aggregate": "risk",
    "parse_risk": "risk",
}

_SUBMODULES = frozenset({"adam", "params", "risk"})

__all__ = sorted(_LAZY)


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
    from . import adam as adam
    from .adam import AdamState as AdamState
    from .adam import Optimizer as Optimizer
    from .adam import apply_updates as apply_updates
    from .adam import clip_by_global_norm as clip_by_global_norm
    from .adam import constant as constant
    from .adam import cosine_decay as cosine_decay
    from .adam import global_norm as global_norm
    from .adam import warmup_cosine as warmup_cosine
    from .params import DEFAULT_BOUNDS as DEFAULT_BOUNDS
    from .params import DEFAULT_DAMPING_RATIO as DEFAULT_DAMPING_RATIO
    from .params import GROUPS as GROUPS
    from .params import KINDS as KINDS
    from .params import Parameterization as Parameterization
    from .params import Theta as Theta
    from .risk import Risk as Risk
    from .risk import aggregate as aggregate
    from .risk import parse_risk as parse_risk
