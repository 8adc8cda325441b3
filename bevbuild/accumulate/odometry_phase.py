"""Phase 1 as this process runs it: one odometry job per sequence (those an interrupted run
finished are taken from `resume.Partial`), the odometry.json entry of each sequence, and
the poses its samples are accumulated with (the estimate, or ground truth where the estimate
is flagged and the recipe says so, or none: left out)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .jobs import OdometryJob


@dataclass
class Odometry:
    """The phase's outcome: every sequence's task result and odometry.json entry, the
    poses to accumulate with, those left out, those an earlier run had done, its seconds."""

    results: dict[str, dict]
    entries: dict[str, dict] = field(default_factory=dict)
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    excluded: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    seconds: float = 0.0


def odometry_jobs(recipe, names: list[str], logs: Path, method: str, num_classes: int):
    """The phase's jobs, one per sequence of `names`, whose logs are in `logs` (absolute)."""
    cfg = recipe.accumulate
    # one registration thread: KISS-ICP's multi-threaded reductions give poses that differ
    # by ~1e-14 from run to run; the workers run sequences in parallel instead (and a Ray
    # task holds one CPU)
    threads = 1
    return [
        OdometryJob(
            name=name,
            log=str(logs / name),
            method=method,
            threads=threads,
            deskew=cfg.deskew,
            num_classes=num_classes,
            taxonomy=recipe.taxonomy,
            embeddings=recipe.embeddings,
            filter_dynamic=cfg.filter_dynamic,
            max_per_class=recipe.thresholds.max_per_class,
            seed=recipe.seed,
        )
        for name in names
    ]


def _finite(value):
    return None if value is None or not math.isfinite(value) else float(value)


def odometry_entry(r: dict, method: str, cfg) -> tuple[dict, np.ndarray | None]:
    """The odometry.json entry of one sequence and the poses to accumulate with (None: left
    out)."""
    from .samples import travelled

    errors = r["errors"] or {}
    entry = {
        "ate_rmse_m": _finite(errors.get("ate_rmse_m")),
        "rel_translation_pct": _finite(errors.get("rel_translation_pct")),
        "rel_rotation_deg_per_100m": _finite(errors.get("rel_rotation_deg_per_100m")),
        "method": method,
        "frames": int(r["frames"]),
        "frames_per_s": r["frames"] / r["seconds"] if method != "gt" and r["seconds"] else None,
        "flagged": False,
        "used": method,
    }
    poses = r["gt"] if method == "gt" else r["estimate"]
    rel = entry["rel_translation_pct"]
    if method != "gt" and rel is not None and rel > cfg.max_rel_translation_pct:
        entry["flagged"] = True
        if cfg.on_bad_odometry == "gt":
            entry["used"], poses = "gt", r["gt"]
        else:
            entry["used"], poses = "excluded", None
    entry["path_length_m"] = (
        float(travelled(poses)[-1]) if poses is not None and len(poses) else None
    )
    return entry, poses


def odometry_fallback(entries: dict[str, dict]) -> list[str]:
    """Sorted names of the sequences whose estimated poses were flagged and replaced by the
    log's ground truth (`on_bad_odometry = "gt"`)."""
    return sorted(n for n, e in entries.items() if e["method"] != "gt" and e["used"] == "gt")


def write_odometry_report(path: Path, entries: dict[str, dict]) -> None:
    """Merge `entries` into `bev/odometry.json` (the entries of other sequences stay)."""
    import json

    from ..atomic import write_json

    merged = {}
    if path.is_file():
        try:
            merged = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            merged = {}
    merged.update(entries)
    write_json(path, merged)
