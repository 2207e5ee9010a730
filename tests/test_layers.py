"""The package's folders are its layers: a module imports only from its own layer or those below.

Order, lowest first: ``errors`` and the private loader; ``runtime``; ``plant``; ``law``;
``simulation``; ``files``; ``robot_formats``; ``identify``; ``cli`` and ``benchmarks``.
``nsi_jax/__init__`` re-exports from every layer and is not checked. Imports are read from the
source (ast), so the test also sees imports inside functions and under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import ROOT

PKG = ROOT / "nsi_jax"
ORDER = (
    "errors",
    "_lazy",
    "runtime",
    "plant",
    "law",
    "simulation",
    "files",
    "robot_formats",
    "identify",
)
TOP = ("cli", "benchmarks")  # may import every layer, and each other


def _layer(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def _imports(path: Path) -> set[str]:
    mod_parts = ["nsi_jax", *path.relative_to(PKG).with_suffix("").parts]
    pkg_parts = mod_parts[:-1]  # __init__ files: mod_parts ends in "__init__"
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("nsi_jax")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("nsi_jax"):
                continue
            if target == "nsi_jax":
                # the package's own dunders (``__version__``) are not a layer
                found |= {f"{target}.{a.name}" for a in node.names if not a.name.startswith("__")}
            else:
                found.add(target)
    return found


def _modules() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py") if p != PKG / "__init__.py")


def test_the_layers_are_the_folders():
    """Every module lives in a layer folder (or is one of the two leaf files)."""
    layers = {_layer(".".join(["nsi_jax", *p.relative_to(PKG).parts])) for p in _modules()}
    stray = sorted(layers - set(ORDER) - set(TOP) - {"errors.py", "_lazy.py"})
    assert not stray, f"modules outside the layer folders: {stray}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PKG)))
def test_imports_go_down_the_layers(path):
    own = _layer(".".join(["nsi_jax", *path.relative_to(PKG).with_suffix("").parts]))
    if own in TOP:
        return
    rank = ORDER.index(own)
    up = sorted(m for m in _imports(path) if _layer(m) not in ORDER[: rank + 1])
    assert not up, f"{path.relative_to(ROOT)} ({own}) imports a higher layer: {up}"


def test_every_package_folder_is_in_the_wheel():
    """pyproject.toml lists its packages by hand: a new folder missing there works in an
    editable install and is absent from the wheel."""
    import tomllib

    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("nsi_jax", "tuning")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert found - listed == set(), f"add to [tool.setuptools] packages: {sorted(found - listed)}"
