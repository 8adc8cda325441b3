"""The importer of a format: its reader class from the registry (bevbuild/log_sources.py),
opened over one sequence folder, or over a dataset's tree of them."""

from __future__ import annotations

import importlib
from pathlib import Path

from ..errors import BevbuildError
from ..log_sources import FORMATS, IMPORTERS


def reader_class(fmt: str) -> type:
    """The reader class of `fmt` (its `format` attribute is `fmt`)."""
    module, _, name = IMPORTERS[fmt].partition(":")
    cls = getattr(importlib.import_module(module), name)
    assert cls.format == fmt, f"{IMPORTERS[fmt]} reads {cls.format!r}, registered as {fmt!r}"
    return cls


def _checked(src: str | Path, fmt: str) -> Path:
    src = Path(src)
    if fmt not in FORMATS:
        raise BevbuildError(f"unknown format {fmt!r} (known: {', '.join(FORMATS)})", src)
    if not src.exists():
        raise BevbuildError("no such directory", src)
    if not src.is_dir():
        raise BevbuildError("not a directory: give one sequence's folder or a dataset's", src)
    return src


def open_source(src: str | Path, fmt: str):
    """The importer of `fmt` over the sequence folder `src` (checks the layout, reads no points)."""
    src = _checked(src, fmt)
    return reader_class(fmt)(src)


def open_tree(src: str | Path, fmt: str, names: list[str] | None = None) -> list:
    """(name, opener) of every sequence of `fmt` under `src` (those in `names`), in order: a
    dataset's root or one sequence's folder (the reader class's `tree`)."""
    src = _checked(src, fmt)
    return reader_class(fmt).tree(src, names)
