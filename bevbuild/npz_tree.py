"""Nested dicts and lists of numpy arrays and scalars as one `.npz` that cannot carry code.

The structure is JSON (stored in the npz as the bytes of member `tree.json`); every numpy
array or numpy scalar is a member of its own, referenced from the JSON by name, so a round
trip gives back the same types (a numpy float64 stays one, a Python float stays one). The
file is read with `allow_pickle=False` and object arrays are refused, so nothing in it runs
when it is read, whoever wrote it. Used for workspace files a later run reads back
(accumulate's `bev/.partial/odometry/`).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

TREE_FORMAT = "bevbuild-npz-tree/1"
_REF = "__npz__"  # {"__npz__": "a3"}: the array member a3
_TREE = "tree"


class NotATree(ValueError):
    """The file is not a readable npz tree (damaged, foreign, or holding objects)."""


def _split(obj: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if a.dtype.hasobject:
            raise TypeError("object arrays cannot be stored in an npz tree")
        name = f"a{len(arrays)}"
        arrays[name] = a
        return {_REF: name, "scalar": isinstance(obj, np.generic)}
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError("npz tree keys must be strings")
        if _REF in obj:
            raise TypeError(f"the key {_REF!r} is reserved")
        return {k: _split(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_split(v, arrays) for v in obj]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in an npz tree")


def _join(obj: Any, members) -> Any:
    if isinstance(obj, dict):
        if _REF in obj:
            name = obj[_REF]
            if not isinstance(name, str) or name == _TREE or name not in members.files:
                raise NotATree(f"reference to a missing member {name!r}")
            a = members[name]
            return a[()] if obj.get("scalar") else a
        return {k: _join(v, members) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, members) for v in obj]
    return obj


def write_tree(path: str | Path, obj: Any) -> None:
    """Write `obj` to `path` atomically (a temporary sibling renamed when complete)."""
    from .atomic import atomic_file

    arrays: dict[str, np.ndarray] = {}
    tree = {"format": TREE_FORMAT, "value": _split(obj, arrays)}
    blob = json.dumps(tree, allow_nan=True).encode()
    with atomic_file(path, "wb") as f:
        np.savez(f, **{_TREE: np.frombuffer(blob, np.uint8)}, **arrays)


def read_tree(path: str | Path) -> Any:
    """The object `write_tree` stored; NotATree for anything else (nothing in it is run)."""
    try:
        members = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        # ValueError includes numpy's refusal of a pickle (allow_pickle=False)
        raise NotATree(str(exc)) from None
    if not isinstance(members, np.lib.npyio.NpzFile):
        raise NotATree("an .npy array, not an npz tree")
    with members:
        try:
            if _TREE not in members.files:
                raise NotATree("no tree member: not an npz tree")
            raw = members[_TREE]
            if raw.dtype != np.uint8 or raw.ndim != 1:
                raise NotATree("the tree member is not JSON bytes")
            tree = json.loads(raw.tobytes().decode())
            if not isinstance(tree, dict) or tree.get("format") != TREE_FORMAT:
                raise NotATree(f"format tag is not {TREE_FORMAT!r}")
            return _join(tree.get("value"), members)
        except NotATree:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            # ValueError: a pickled member refused, bad JSON (UnicodeDecodeError too)
            raise NotATree(str(exc)) from None
