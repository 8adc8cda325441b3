"""`import-logs`: recorded LiDAR sequences into `bevbuild-log/1`, the format the procedural world
writes, so every later stage treats real and simulated data alike.

Formats (one module each, a class with `__len__` / `__getitem__` over one sequence folder):
`semantickitti` (the SemanticKITTI layout, `sequences/NN/`) and `carla` (CARLA semantic-LiDAR
recordings). See docs/importing.md for the layouts and what maps to what.
"""

from __future__ import annotations

import contextlib
import re
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import BevbuildError

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace

FORMATS = ("semantickitti", "carla")
_SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ImportLogsWarning(UserWarning):
    """Something the user should know about an import that still went through."""


def open_source(src: str | Path, fmt: str):
    """The importer of `fmt` over the sequence folder `src` (checks the layout, reads no points)."""
    src = Path(src)
    if fmt not in FORMATS:
        raise BevbuildError(f"unknown format {fmt!r} (known: {', '.join(FORMATS)})", src)
    if not src.exists():
        raise BevbuildError("no such directory", src)
    if not src.is_dir():
        raise BevbuildError("not a directory: give one sequence's folder", src)
    if fmt == "semantickitti":
        from .semantickitti import SemanticKittiSequence

        return SemanticKittiSequence(src)
    from .carla import CarlaSequence

    return CarlaSequence(src)


def map_labels(labels: np.ndarray, taxonomy, policy: str, unlabeled: int, path: Path):
    """(uint16 taxonomy ids, number of unknown labels mapped to `unlabeled`).

    Both shipped taxonomies use the source's own label ids, so a known label keeps its id.
    """
    known = taxonomy.known(labels)
    if known.all():
        return labels.astype(np.uint16), 0
    if policy != "unlabeled":
        value = int(labels[~known][0])
        raise BevbuildError(
            f"unknown label {value} (not in taxonomy {taxonomy.name}); set `[import] "
            'unknown_labels = "unlabeled"` in the recipe to import such points as unlabeled',
            path,
        )
    out = np.where(known, labels, unlabeled).astype(np.uint16)
    return out, int((~known).sum())


def import_logs(
    ws: Workspace,
    recipe: Recipe,
    src: str | Path,
    fmt: str,
    sequence: str | None = None,
    progress: bool = True,
) -> dict:
    """Import one recorded sequence folder into `ws.log(<sequence>)`, frame by frame.

    Returns a summary: sequence, format, path, frames, points, labelled, unknown labels mapped,
    duration and distance travelled (from the poses), seconds taken and the warnings raised
    (also issued as `ImportLogsWarning`s). Bad input raises a one-line `BevbuildError` naming the
    file, and leaves nothing behind.
    """
    from ..logs import LogWriter
    from ..taxonomy import Taxonomy

    started = time.perf_counter()
    source = open_source(src, fmt)
    name = sequence or source.name
    if not _SEQUENCE_NAME.match(name):
        raise BevbuildError(
            f"sequence name {name!r} must be letters, digits, '.', '_' or '-'; pass --sequence",
            src,
        )
    taxonomy = Taxonomy.load(source.taxonomy)
    policy = recipe.import_.unknown_labels
    unlabeled = taxonomy.by_name("unlabeled").id
    notes = list(source.warnings)
    recipe_taxonomy = Path(recipe.taxonomy).stem
    if recipe_taxonomy != taxonomy.name:
        notes.append(
            f"{recipe.source}: the recipe's taxonomy is {recipe.taxonomy!r}, but {fmt} logs are "
            f"labelled in {taxonomy.name!r}; build datasets from them with a recipe whose "
            f"taxonomy = {taxonomy.name!r}"
            + (" (pipelines/semantickitti.toml)" if fmt == "semantickitti" else "")
        )
    for note in notes:
        warnings.warn(note, ImportLogsWarning, stacklevel=2)

    out = ws.log(name)
    provenance = {
        "format": fmt,
        "source_path": str(Path(src).resolve()),
        "unknown_labels": policy,
        **source.describe(),
    }
    n_points = 0
    n_unknown = 0
    positions = []
    from ..progress import bar as progress_bar

    with contextlib.ExitStack() as stack:
        writer = stack.enter_context(
            LogWriter(
                out,
                sequence=name,
                source=fmt,
                taxonomy=taxonomy.name,
                sensor=source.sensor,
                extra={"import": provenance},
            )
        )
        bar = stack.enter_context(progress_bar(progress))
        task = bar.add_task(f"import {name}", total=len(source))
        for i in range(len(source)):
            frame = source[i]
            label, unknown = map_labels(frame.label, taxonomy, policy, unlabeled, frame.label_file)
            writer.write_frame(
                frame.frame,
                frame.timestamp,
                frame.pose,
                frame.xyz,
                frame.t,
                frame.instance,
                label=label,
            )
            n_points += len(frame.xyz)
            n_unknown += unknown
            if frame.pose is not None:
                positions.append(frame.pose[:3, 3].copy())
            bar.advance(task)
        if n_unknown:
            note = (
                f"{Path(src) / ('labels' if fmt == 'semantickitti' else '')}: {n_unknown} point(s) "
                f"with labels unknown to taxonomy {taxonomy.name} imported as unlabeled"
            )
            notes.append(note)
            warnings.warn(note, ImportLogsWarning, stacklevel=2)
        writer.meta["import"]["unknown_mapped"] = n_unknown
    recipe.write_resolved(out)

    first, last = source.times[0], source.times[-1]
    steps = np.diff(np.asarray(positions), axis=0) if len(positions) > 1 else np.zeros((0, 3))
    return {
        "sequence": name,
        "format": fmt,
        "source": str(src),
        "path": str(out),
        "frames": len(source),
        "points": n_points,
        "labelled": source.labelled,
        "unknown_mapped": n_unknown,
        "has_poses": len(positions) == len(source),
        "duration_s": float(last - first),
        "distance_m": float(np.linalg.norm(steps, axis=1).sum()),
        "seconds": time.perf_counter() - started,
        "warnings": notes,
    }
