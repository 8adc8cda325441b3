"""The jobs of accumulate's two per-sequence tasks: frozen dataclasses, picklable for a spawn
process pool and Ray, with every path absolute (a Ray worker runs elsewhere).

`OdometryJob` is phase 1 (`tasks.odometry_task`), `AccumulateJob` phase 2
(`tasks.accumulate_task`); `SweepFilter` is how one sweep's points become a fine world map
(`sweeps.sweep_map`) and `bev.Grid` the BEV grid they are binned into.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from .bev import Grid

OdometryMethod = Literal["kiss-icp", "open3d", "gt"]
METHODS: tuple[str, ...] = get_args(OdometryMethod)


@dataclass(frozen=True, kw_only=True)
class OdometryJob:
    """Phase 1 of one sequence: its poses, their errors and its label histogram."""

    name: str  # the sequence
    log: str  # the log's folder
    method: str  # one of METHODS
    num_classes: int  # the taxonomy's classes (the histogram's length)
    taxonomy: str  # the recipe's taxonomy (a name, for Taxonomy.load)
    filter_dynamic: bool  # whether to fit the `dynamic` filter's τ
    max_per_class: int  # points per side of that fit (the recipe's [thresholds])
    seed: int  # the recipe's seed (that fit's draw)
    threads: int = 1  # registration threads (one: deterministic poses)
    deskew: bool | None = None  # the recipe's `deskew`; None: whether the log says it is raw
    embeddings: str | None = None  # the recipe's embeddings file, or None


@dataclass(frozen=True, kw_only=True)
class SweepFilter:
    """Which points of a sweep a map keeps: below `max_height` above the ground, and not of a
    dynamic class (by label) or not similar enough to `dynamic` (open-vocabulary)."""

    mode: str  # "counts" (labelled logs) or "dense" (open-vocabulary logs)
    mount_height: float  # sensor height above the ground (m)
    max_height: float  # the recipe's max_height_m
    lookup: np.ndarray  # label id -> taxonomy row (-1: not a class)
    keep: np.ndarray  # (C,) bool: the classes kept (counts)
    dynamic: np.ndarray  # (D,) the `dynamic` query embedding
    tau: float | None  # the dynamic filter's threshold (dense), None: no filter
    period_s: float  # seconds per sweep (deskewing)


@dataclass(frozen=True, kw_only=True, eq=False)
class AccumulateJob:
    """Phase 2 of one sequence: accumulate its samples and write them into its split's store
    from row `offset` on."""

    name: str  # the sequence
    log: str  # the log's folder
    store: str  # the split's store being built
    offset: int  # the sequence's first row in the store
    poses: np.ndarray  # (N, 4, 4) the poses accumulated with
    present: np.ndarray  # (S,) each sample's present frame
    start: np.ndarray  # (S,) each sample's first past frame
    end: np.ndarray  # (S,) each sample's last future frame
    augmentation: np.ndarray  # (S, copies, 6) each copy's augmentation (augment.py)
    grid: Grid  # the BEV grid and the fine map's cell
    points: SweepFilter  # which points of each sweep are accumulated
    deskew: bool  # whether sweeps are deskewed by the motion to the next pose
    num_classes: int  # the taxonomy's classes (the depth of a counts map)


def frame_span(job: AccumulateJob) -> int:
    """The frames `tasks.accumulate_task` reads for `job`: its first sample's first past
    frame to its last sample's last future frame (what its progress reports add up to)."""
    return int(job.end[-1]) - int(job.start[0]) + 1 if len(job.present) else 0
