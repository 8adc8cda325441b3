"""The logs folder before work: whether it can be written, and the logs already complete and
current (kept on a rerun, so a rerun after an interruption generates only what is missing).
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import BevbuildError
from ..recipe import SensorConfig, SequenceSpec
from .sequence import FIGURE_NAME, generator_config


def check_writable(directory: Path) -> None:
    """Create the logs folder if need be and write a probe file: a one-line error if not."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BevbuildError(f"cannot write here: {exc.strerror or exc}", directory) from None


def complete_log(path: Path, spec: SequenceSpec, sensor: SensorConfig) -> dict | None:
    """The summary of the log at `path` if it is complete and what `spec` and `sensor` would
    generate (its generator config is theirs), else None."""
    import json

    if not all((path / f).is_file() for f in ("meta.json", "frames.parquet", "points.parquet")):
        return None
    if not (path / FIGURE_NAME).is_file():  # written after the log: its absence is a cut-off
        return None
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    want = json.loads(json.dumps(generator_config(spec, sensor)))
    world = meta.get("world") or {}
    if meta.get("sequence") != spec.name or meta.get("generator") != want:
        return None
    return {
        "sequence": spec.name,
        "scenario": spec.scenario,
        "seed": spec.seed,
        "frames": int(meta.get("n_frames", spec.frames)),
        "points": int(meta.get("n_points", 0)),
        "distance_m": float(world.get("distance_m", 0.0)),
        "labels": dict(world.get("label_points", {})),
        "seconds": 0.0,
        "path": str(path),
        "kept": True,
    }
