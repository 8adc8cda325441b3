"""The import stage: one recorded sequence folder into `WORKSPACE/logs/<sequence>/`."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from .formats import open_source
from .frames import write_frames
from .notes import taxonomy_notes, unknown_labels_note, warn
from .output import provenance, sequence_name, summary

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace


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
    name = sequence_name(sequence or source.name, src)
    taxonomy = Taxonomy.load(source.taxonomy)
    policy = recipe.import_.unknown_labels
    notes = [*source.warnings, *taxonomy_notes(recipe, source, taxonomy)]
    for note in notes:
        warn(note)

    out = ws.log(name)
    meta = {"import": provenance(src, fmt, policy, source)}
    with LogWriter(
        out, sequence=name, source=fmt, taxonomy=taxonomy.name, sensor=source.sensor, extra=meta
    ) as writer:
        written = write_frames(writer, source, taxonomy, policy, name, progress)
        if written.unknown:
            notes.append(unknown_labels_note(src, source, written.unknown, taxonomy))
            warn(notes[-1])
        writer.meta["import"]["unknown_mapped"] = written.unknown
    recipe.write_resolved(out)
    return summary(name, fmt, src, out, source, written, notes, started)
