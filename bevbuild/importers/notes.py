"""What an import tells the user: `ImportLogsWarning`s, one line each (the CLI prints them as
`warning: ...`; the summary lists them)."""

from __future__ import annotations

import warnings
from pathlib import Path


class ImportLogsWarning(UserWarning):
    """Something the user should know about an import that still went through."""


def warn(note: str) -> None:
    """Issue `note`, attributed to the caller of `import_logs` or `import_tree`
    (warn <- _import_one <- import_logs <- caller)."""
    warnings.warn(note, ImportLogsWarning, stacklevel=4)


def taxonomy_notes(recipe, source, taxonomy) -> list[str]:
    """A note when the recipe's taxonomy is not the one the source's labels use."""
    if Path(recipe.taxonomy).stem == taxonomy.name:
        return []
    hint = f" (pipelines/{source.shipped_recipe}.toml)" if source.shipped_recipe else ""
    return [
        f"{recipe.source}: the recipe's taxonomy is {recipe.taxonomy!r}, but {source.format} logs "
        f"are labelled in {taxonomy.name!r}; build datasets from them with a recipe whose "
        f"taxonomy = {taxonomy.name!r}" + hint
    ]


def unknown_labels_note(src, source, unknown: int, taxonomy) -> str:
    """How many points with labels unknown to the taxonomy were imported as unlabeled."""
    return (
        f"{Path(src) / source.labels_folder}: {unknown} point(s) "
        f"with labels unknown to taxonomy {taxonomy.name} imported as unlabeled"
    )
