"""What an import writes besides the frames: the sequence's name, the provenance in its
`meta.json` (under `import`) and the summary it returns."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import BevbuildError
from ..hashing import short_hash
from ..recipe import SEQUENCE_NAME


def sequence_name(name: str, src) -> str:
    """`name` if it is a folder name for WORKSPACE/logs/ (else an error naming SRC)."""
    if not re.match(SEQUENCE_NAME, name):
        raise BevbuildError(
            f"sequence name {name!r} must be letters, digits, '.', '_' or '-'; pass --sequence",
            src,
        )
    return name


def provenance(src, fmt: str, policy: str, source) -> dict:
    """Where the log came from and how it was imported (`meta.json`, under `import`)."""
    return {
        "format": fmt,
        "source_path": str(Path(src).resolve()),
        "unknown_labels": policy,
        **source.describe(),
    }


def input_fingerprint(fmt: str, recipe, source) -> str:
    """The short hash of what an import's log depends on: format, label policy, software and
    every input file's path, size and modification time (no file is read)."""
    files = []
    for path in source.input_files():
        stat = path.stat()
        files.append([str(path.resolve()), stat.st_size, stat.st_mtime_ns])
    policy = recipe.import_.unknown_labels
    return short_hash(json.dumps([fmt, policy, __version__, source.name, files]))


def already_imported(log: Path, fmt: str, recipe, source) -> bool:
    """Whether `log` is a complete import of `source` with the same fingerprint (a log is
    renamed into place only when complete, so its meta.json marks a finished import)."""
    try:
        meta = json.loads((log / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    stored = (meta.get("import") or {}).get("fingerprint") if isinstance(meta, dict) else None
    return stored == input_fingerprint(fmt, recipe, source)


def summary(name, fmt, src, out, source, written, notes: list[str], started: float) -> dict:
    """The summary `import_logs` returns (see there)."""
    first, last = source.times[0], source.times[-1]
    positions = written.positions
    steps = np.diff(np.asarray(positions), axis=0) if len(positions) > 1 else np.zeros((0, 3))
    return {
        "sequence": name,
        "format": fmt,
        "source": str(src),
        "path": str(out),
        "frames": len(source),
        "points": written.points,
        "labelled": source.labelled,
        "unknown_mapped": written.unknown,
        "has_poses": len(positions) == len(source),
        "duration_s": float(last - first),
        "distance_m": float(np.linalg.norm(steps, axis=1).sum()),
        "seconds": time.perf_counter() - started,
        "warnings": notes,
    }
