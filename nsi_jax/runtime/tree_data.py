"""Pytree structures as plain data: how a stored program's output tree is written and read.

A structure is written as nested ``[kind, aux, children]`` lists (see below) and read back
through a registry of the classes allowed in it (:func:`register_tree_class`): nothing is
imported or evaluated by name.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

# An output tree is stored as nested [kind, aux, children] lists ("*" for a leaf): kind is
# "tuple", "list", "dict", "None" or the name of a class registered with register_tree_class;
# aux is the node's static data (dict keys, a dataclass's static fields) as JSON values, tuples
# written {"tuple": [...]}. Reading one resolves kinds through that registry only, and checks
# each node's arity against its class before jax builds it (a custom node with missing
# children crashes jaxlib's unflatten).

# registered name -> (class, number of children, number of static fields or None: no aux)
_TREE_CLASSES: dict[str, tuple[type, int, int | None]] = {}
_BUILTIN_NODES: dict[str, type] = {"tuple": tuple, "list": list, "dict": dict, "None": type(None)}
_BUILTIN_KINDS = {cls: kind for kind, cls in _BUILTIN_NODES.items()}
_LEAF = "*"
_LEAF_DEF = jax.tree.structure(0)


def _class_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_tree_class(cls: type) -> type:
    """Allow ``cls`` in the output tree of a stored program: a NamedTuple, or a dataclass
    registered with ``jax.tree_util.register_dataclass`` (static fields marked
    ``metadata={"static": True}``, holding plain data: strings, numbers, tuples). Returns
    ``cls``, so it can decorate the class. A program whose outputs hold an unregistered class
    still runs, but is not written (a :class:`ProgramCacheWarning` names the class)."""
    if isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields"):
        arity: tuple[int, int | None] = (len(cls._fields), None)
    elif isinstance(cls, type) and dataclasses.is_dataclass(cls):
        static = [bool(f.metadata.get("static", False)) for f in dataclasses.fields(cls)]
        arity = (static.count(False), static.count(True))
    else:
        raise TypeError(f"register_tree_class takes a NamedTuple or a dataclass, not {cls!r}")
    _TREE_CLASSES[_class_name(cls)] = (cls, *arity)
    return cls


def _check_arity(kind: str, aux, n_children: int) -> None:
    """ValueError unless a node of ``kind`` with static data ``aux`` may have ``n_children``."""
    if kind == "dict":
        if not (isinstance(aux, list) and len(aux) == n_children == len(set(map(repr, aux)))):
            raise ValueError("dict keys do not match its entries")
    elif kind in ("tuple", "list", "None"):
        if aux is not None or (kind == "None" and n_children):
            raise ValueError(f"{kind} node with static data or children")
    else:
        _, n, n_aux = _TREE_CLASSES[kind]
        ok = aux is None if n_aux is None else isinstance(aux, tuple) and len(aux) == n_aux
        if not ok or n != n_children:
            raise ValueError(f"{kind} node does not match its fields")


def _aux_to_data(x):
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, (tuple, list)):
        items = [_aux_to_data(v) for v in x]
        return {"tuple": items} if isinstance(x, tuple) else items
    raise ValueError(f"static tree data of type {type(x).__name__} is not plain data")


def _aux_from_data(x):
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, list):
        return [_aux_from_data(v) for v in x]
    if isinstance(x, dict) and list(x) == ["tuple"] and isinstance(x["tuple"], list):
        return tuple(_aux_from_data(v) for v in x["tuple"])
    raise ValueError("malformed static tree data")


def tree_to_data(treedef) -> Any:
    """``treedef`` as JSON-serializable data; ValueError for a class not registered with
    :func:`register_tree_class` or static data that is not plain."""
    node = treedef.node_data()
    if node is None:
        return _LEAF
    cls, aux = node
    kind = _BUILTIN_KINDS.get(cls)
    if kind is None:
        kind = _class_name(cls)
        if _TREE_CLASSES.get(kind, (None,))[0] is not cls:
            raise ValueError(f"output class {kind} is not registered (register_tree_class)")
    children = treedef.children()
    _check_arity(kind, aux, len(children))  # written only if it will read back
    return [kind, _aux_to_data(aux), [tree_to_data(c) for c in children]]


def tree_from_data(data) -> Any:
    """The treedef that :func:`tree_to_data` wrote; ValueError for anything else (an unknown
    kind, a node whose static data does not fit its children)."""
    treedef = _node_from_data(data)
    # the registered classes build it and flatten back to it (no stray or missing children)
    if jax.tree.structure(treedef.unflatten([0] * treedef.num_leaves)) != treedef:
        raise ValueError("tree structure does not rebuild itself")
    return treedef


def _node_from_data(data):
    if data == _LEAF:
        return _LEAF_DEF
    if not (isinstance(data, list) and len(data) == 3 and isinstance(data[0], str)):
        raise ValueError("malformed tree structure")
    kind, aux, children = data[0], _aux_from_data(data[1]), data[2]
    if kind in _BUILTIN_NODES:
        cls = _BUILTIN_NODES[kind]
    elif kind in _TREE_CLASSES:
        cls = _TREE_CLASSES[kind][0]
    else:
        raise ValueError(f"tree node {kind[:80]!r} is not a registered class")
    if not isinstance(children, list):
        raise ValueError("malformed tree structure")
    _check_arity(kind, aux, len(children))
    nodes = [_node_from_data(c) for c in children]
    return _LEAF_DEF.from_node_data_and_children(jax.tree_util.default_registry, (cls, aux), nodes)
