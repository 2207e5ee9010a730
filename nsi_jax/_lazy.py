"""Submodules loaded on first attribute access (PEP 562), for the package and its layers."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from typing import Any


def submodules(
    package: str, names: Iterable[str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` that import ``package.<name>`` on first access
    (``nsi_jax.simulation.engine`` after a bare ``import nsi_jax``); importing a submodule makes
    it an attribute of its package, so each is looked up once."""
    known = frozenset(names)

    def __getattr__(name: str) -> Any:
        if name not in known:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return importlib.import_module(f"{package}.{name}")

    def __dir__() -> list[str]:
        return sorted(set(vars(importlib.import_module(package))) | known)

    return __getattr__, __dir__
