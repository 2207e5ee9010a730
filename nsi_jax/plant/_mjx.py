"""Import ``mujoco.mjx`` quietly and without its mesh libraries.

Two things happen here, once, when nsi_jax first imports MJX:

- The optional Warp backend is absent on CPU installs; mujoco-mjx 3.17 reports that with two
  ``print`` calls at import. Those two lines are swallowed; anything else printed is passed on.
- MJX's mesh module imports ``trimesh`` and ``scipy.spatial`` at the top (~0.7 s of a 1.1 s
  MJX import on 2 cores) but only uses them when a model with mesh geoms is put on the device
  (convex hulls). While MJX is imported, those two names are bound to stand-ins that import the
  real library on first use; afterwards ``sys.modules`` is left as it was, so any later
  ``import trimesh`` or ``scipy.spatial`` is the real one. A library that is already imported
  is used as it is.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import sys
import types
from collections.abc import Iterator

# (module name, attribute MJX reads while it is imported: annotations in a def line)
_DEFERRED = {"trimesh": ("Trimesh",), "scipy.spatial": ()}


class _Deferred(types.ModuleType):
    """Stands for the module ``name`` until one of its attributes is used: then imports it.
    While MJX is being imported, the attributes MJX reads at definition time are given as
    placeholders that import the module when called."""

    def __init__(self, name: str, at_import: tuple[str, ...]):
        super().__init__(name)
        self._at_import = at_import
        self._importing = True

    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        if self._importing and attr in self._at_import:
            name = self.__name__

            def placeholder(*args, **kwargs):
                return getattr(importlib.import_module(name), attr)(*args, **kwargs)

            placeholder.__qualname__ = f"{name}.{attr}"
            return placeholder
        return getattr(importlib.import_module(self.__name__), attr)


@contextlib.contextmanager
def _mesh_libraries_deferred() -> Iterator[None]:
    stand_ins = {}
    for name, at_import in _DEFERRED.items():
        if name not in sys.modules:
            stand_ins[name] = sys.modules[name] = _Deferred(name, at_import)
    parent = importlib.import_module("scipy") if "scipy.spatial" in stand_ins else None
    if parent is not None:  # `from scipy import spatial` reads the package attribute first
        parent.spatial = stand_ins["scipy.spatial"]
    try:
        yield
    finally:
        for name, mod in stand_ins.items():
            mod._importing = False
            if sys.modules.get(name) is mod:
                del sys.modules[name]
        if parent is not None and parent.__dict__.get("spatial") is stand_ins["scipy.spatial"]:
            del parent.spatial  # scipy's own lazy __getattr__ imports the real one again


_buf = io.StringIO()
with contextlib.redirect_stdout(_buf), _mesh_libraries_deferred():
    from mujoco import mjx as mjx

for _line in _buf.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line, file=sys.stdout)
del _buf

# cheaper derivatives for MJX's scalar-indexed math helpers, same values (see _mjx_autodiff)
from . import _mjx_autodiff  # noqa: E402

_mjx_autodiff.install()
