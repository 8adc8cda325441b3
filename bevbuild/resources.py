"""Where the shipped recipes and taxonomy tables are: inside a wheel, or in the source tree."""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def data_root() -> Path:
    # A wheel carries them in bevbuild/_data (see pyproject's force-include); an editable or
    # source checkout has them at the top of the tree.
    packaged = _PACKAGE / "_data"
    return packaged if packaged.is_dir() else _PACKAGE.parent


def pipelines_dir() -> Path:
    return data_root() / "pipelines"


def taxonomy_dir() -> Path:
    return data_root() / "taxonomy"
