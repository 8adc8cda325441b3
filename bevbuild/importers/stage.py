"""The import stage: recorded sequences into `WORKSPACE/logs/<sequence>/`, one sequence folder
(`import_logs`) or every sequence of a dataset's tree (`import_tree`) under one progress bar."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import BevbuildError
from .formats import open_source, open_tree
from .frames import write_frames
from .notes import taxonomy_notes, unknown_labels_note, warn
from .output import already_imported, input_fingerprint, provenance, sequence_name, summary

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
    file, and leaves nothing behind. Importing again replaces the sequence.
    """
    from ..progress import bar as progress_bar

    started = time.perf_counter()
    source = open_source(src, fmt)
    with progress_bar(progress) as bar:
        return _import_one(ws, recipe, src, fmt, source, sequence, bar, started)


def import_tree(
    ws: Workspace,
    recipe: Recipe,
    src: str | Path,
    fmt: str,
    names: list[str] | None = None,
    sequence: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> dict:
    """Import every sequence under `src` (a dataset's root or one sequence's folder; those in
    `names` when given) under one progress bar, one sequence at a time.

    A sequence whose log is already there from the same input files (sizes and modification
    times), format, options and software is kept (unless `force`), so an interrupted import
    resumes where it stopped. `sequence` renames the output when one sequence is imported.
    Returns {"sequences": [summary of each imported sequence, as `import_logs`'s],
    "kept": [names already imported], "seconds"}.
    """
    from ..progress import bar as progress_bar

    started = time.perf_counter()
    openers = open_tree(src, fmt, names)
    if sequence is not None and len(openers) != 1:
        raise BevbuildError(
            f"--sequence names one sequence, but {len(openers)} are to be imported", src
        )
    sources = [(sequence or name, opener()) for name, opener in openers]
    out: dict = {"sequences": [], "kept": []}
    with progress_bar(progress) as bar:
        task = bar.add_task(f"import {Path(src).name}", total=sum(len(s) for _, s in sources))
        for name, source in sources:
            name = sequence_name(name, src)
            if not force and already_imported(ws.log(name), fmt, recipe, source):
                out["kept"].append(name)
                bar.advance(task, len(source))
                continue
            one = _import_one(ws, recipe, src, fmt, source, name, bar, time.perf_counter(), task)
            out["sequences"].append(one)
    out["seconds"] = time.perf_counter() - started
    return out


def _import_one(ws, recipe, src, fmt, source, sequence, bar, started, task=None) -> dict:
    """One opened source into `ws.log(name)`: its warnings, the frames, the summary."""
    from ..logs import LogWriter
    from ..taxonomy import Taxonomy

    name = sequence_name(sequence or source.name, src)
    taxonomy = Taxonomy.load(source.taxonomy)
    policy = recipe.import_.unknown_labels
    notes = [*source.warnings, *taxonomy_notes(recipe, source, taxonomy)]
    for note in notes:
        warn(note)
    if task is None:
        task = bar.add_task(f"import {name}", total=len(source))

    out = ws.log(name)
    meta = {"import": provenance(src, fmt, policy, source)}
    meta["import"]["fingerprint"] = input_fingerprint(fmt, recipe, source)
    with LogWriter(
        out, sequence=name, source=fmt, taxonomy=taxonomy.name, sensor=source.sensor, extra=meta
    ) as writer:
        written = write_frames(writer, source, taxonomy, policy, bar, task)
        if written.points == 0 and len(source):  # (a log, but nothing to accumulate)
            notes.append(f"{src}: all {len(source)} frames are empty (no points)")
            warn(notes[-1])
        if written.unknown:
            notes.append(unknown_labels_note(src, source, written.unknown, taxonomy))
            warn(notes[-1])
        writer.meta["import"]["unknown_mapped"] = written.unknown
    recipe.write_resolved(out)
    return summary(name, fmt, src, out, source, written, notes, started)
