"""Accumulate's two tasks, streaming over frames, run by `bevbuild.executor.TaskQueue`
(in-process, a spawn process pool, or Ray tasks; `running.py`).

`odometry_task` (phase 1) reads every sweep once, estimates poses and counts the labels the
dynamic filter is fit on. `accumulate_task` (phase 2) reads every sweep once more and adds
it to the fine world map; two rolling maps hold the past window up to the present (A, x)
and the future window after it (B), so x = bin(A) and x* = bin(A) + bin(B) (every cell
observed in x is observed in x*). Between two samples the frames that entered or left each
window are added or subtracted, so memory is bounded by the window and the cost of a sample
by the window's area.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..taxonomy import rows_of
from .bev import FineMap
from .binning import CountsBinner, bin_sample_plain
from .dynamic import fit_dynamic
from .ground_removal import registration_mask
from .jobs import AccumulateJob, OdometryJob
from .odometry import estimate_poses, relative_to_first, trajectory_errors
from .sensor_meta import max_range, mount_height, needs_deskew, sweep_period
from .sweeps import sweep_map

Report = Callable[[int], None]


# ---- phase 1: odometry ---------------------------------------------------------------------


def odometry_task(job: OdometryJob, report: Report | None = None) -> dict[str, Any]:
    """Poses (estimated or ground truth), their errors, the label histogram and the dynamic
    filter of one log; `report(1)` per frame read."""
    from ..taxonomy import Taxonomy
    from .reading import SweepReader

    reader = SweepReader(job.log)
    # the points' times only to deskew (the stage's registration uses them for nothing else)
    reader.times = needs_deskew(reader.meta, job.deskew)
    t0 = time.perf_counter()
    first = reader[0].xyz if len(reader) else None
    mount = mount_height(reader.meta, first)
    rng_max = max_range(reader.meta, first)
    tax = Taxonomy.load(job.taxonomy, job.embeddings)
    lookup = tax.label_lookup()
    if reader.embedding_dim is not None:
        lookup = None
    select = registration_mask(tax, lookup)
    hist = np.zeros(job.num_classes, np.int64) if lookup is not None else None

    if lookup is not None:
        is_class = lookup >= 0

    def count(frame) -> None:
        if hist is not None:  # by label id, then by class: one pass over the sweep
            ids = np.bincount(np.minimum(frame.label, len(lookup) - 1), minlength=len(lookup))
            if ids[~is_class].any():
                rows = rows_of(lookup, frame.label)
                _check_labels(reader, frame.frame, frame.label, rows, tax)
            np.add.at(hist, lookup[is_class], ids[is_class])
        if report is not None:
            report(1)

    out: dict[str, Any] = {
        "name": job.name,
        "frames": len(reader),
        "frame_ids": reader.frame_ids,
        "has_gt": bool(reader.has_poses),
        "gt": reader.poses if reader.has_poses else None,
        "mount_height_m": mount,
        "max_range_m": rng_max,
        "deskew": needs_deskew(reader.meta, job.deskew),
        "period_s": sweep_period(reader.meta, reader.timestamps),
        "estimate": None,
        "errors": None,
    }
    if job.method == "gt":
        if hist is not None:
            _label_histogram(reader, lookup, hist, tax)
        if report is not None:
            report(len(reader))
    else:
        est = estimate_poses(
            reader,
            job.method,
            rng_max,
            mount,
            threads=job.threads,  # one thread: deterministic poses
            deskew_period=out["period_s"] if out["deskew"] else None,
            select=select,
            on_frame=count,
        )
        if reader.has_poses and len(reader):
            est = reader.poses[0] @ est  # the estimate in the ground truth's world frame
            out["errors"] = trajectory_errors(
                relative_to_first(reader.poses), relative_to_first(est)
            )
        out["estimate"] = est
    out["seconds"] = time.perf_counter() - t0
    out["histogram"] = hist
    out["dynamic"] = None
    if hist is not None:
        out["dynamic"] = fit_dynamic(
            tax,
            hist,
            enabled=job.filter_dynamic,
            max_per_class=job.max_per_class,
            seed=job.seed,
        )
    return out


def _label_histogram(reader, lookup: np.ndarray, hist: np.ndarray, tax) -> None:
    """Label counts from the label column alone, one row group at a time."""
    pf = reader._pf
    frame_of = {rg: frame for frame, rg in reader._row_group_of.items()}
    for rg in range(pf.metadata.num_row_groups):
        labels = pf.read_row_group(rg, columns=["label"]).column("label").to_numpy()
        rows = rows_of(lookup, labels)
        _check_labels(reader, frame_of.get(rg, -1), labels, rows, tax)
        hist += np.bincount(rows, minlength=len(hist))


def _check_labels(reader, frame: int, labels: np.ndarray, rows: np.ndarray, tax) -> None:
    """Every label of a frame is a class of the taxonomy (validate's check), else one line."""
    if rows.size and rows.min() < 0:
        from ..errors import BevbuildError
        from ..log_checks import label_problem

        what = label_problem(frame, labels, lambda ids: rows >= 0)
        raise BevbuildError(f"{what} {tax.name!r}", reader.path / "points.parquet")


# ---- phase 2: accumulation -----------------------------------------------------------------


def accumulate_task(job: AccumulateJob, report: Report | None = None) -> dict[str, Any]:
    """Accumulate a sequence's samples (all, or a run of them: `job.present` etc.) and write
    them into its split's store; `report(n)` as frames are read: `frame_span(job)` in all."""
    from threadpoolctl import threadpool_limits

    # one BLAS thread (a pool's workers have one already): the sweeps' (N, 3) @ (3, 3) world
    # transform took 10-20x longer with two threads on a busy 2-core machine; same values
    with threadpool_limits(limits=1, user_api="blas"):
        return _accumulate(job, report)


def _accumulate(job: AccumulateJob, report: Report | None) -> dict[str, Any]:
    from ..dataset import MapWriter
    from .reading import SweepReader

    t0, cpu0 = time.perf_counter(), time.process_time()
    # the point times too, deskewing or not: reading them checks them (a NaN time is the
    # log's error, as `bevbuild validate` says; phase 1 reads them only to deskew)
    reader = SweepReader(job.log)
    writer = MapWriter(job.store)
    grid = job.grid
    poses = np.asarray(job.poses)
    present, start, end = (np.asarray(a, np.int64) for a in (job.present, job.start, job.end))
    params = np.asarray(job.augmentation, np.float32)
    dense = job.points.mode == "dense"
    dim = len(job.points.dynamic) if dense else None
    depth = dim if dense else job.num_classes
    cache: dict[int, FineMap] = {}
    loaded = int(start[0]) - 1 if len(start) else -1  # (a job may begin mid-sequence)
    a_map, b_map = FineMap.empty(grid.fine, dim), FineMap.empty(grid.fine, dim)
    s0, p0, e0 = 0, -1, -1
    row = int(job.offset)
    saturated = 0
    peak_entries = peak_cached = 0
    binner = None  # counts on an even grid: one binner, its buffers kept from sample to sample
    if not dense and grid.size % 2 == 0:
        binner = CountsBinner(grid, depth, params.shape[1])

    def frame_map(k: int) -> FineMap:
        delta = None
        if job.deskew:  # motion over this sweep: to the next pose (or the last)
            a, b = (k, k + 1) if k + 1 < len(poses) else (k - 1, k)
            delta = np.linalg.inv(poses[a]) @ poses[b] if a >= 0 else np.eye(4)
        return sweep_map(reader[k], poses[k], job.points, grid.fine, delta)

    def load(upto: int) -> None:
        nonlocal loaded
        for k in range(loaded + 1, upto + 1):
            if not dense:  # (dense frames are built on demand by `get`)
                cache[k] = frame_map(k)
            if report is not None:
                report(1)
        loaded = max(loaded, upto)

    def get(k: int) -> FineMap:
        # Counts maps keep every frame of the window (small); open-vocabulary frames carry a
        # D-vector per entry, so they are rebuilt from the log when needed again (memory:
        # the two window maps only).
        if k not in cache:
            cache[k] = frame_map(k)
        return cache[k]

    for j in range(len(present)):
        s, p, e = int(start[j]), int(present[j]), int(end[j])
        # A (past to present) first, so the frames leaving the past window can be dropped
        # before the future window loads: the cache never holds more than one window.
        load(p)
        a_add = range(max(p0, s - 1) + 1, p + 1)
        a_rem = range(s0, min(s - 1, p0) + 1)
        a_map = a_map.combined([get(k) for k in a_add], [get(k) for k in a_rem])
        for k in [k for k in cache if k < s or (dense and k not in range(p0 + 1, p + 1))]:
            del cache[k]
        load(e)
        peak_cached = max(peak_cached, len(cache))
        b_add = range(max(e0, p) + 1, e + 1)
        b_rem = range(p0 + 1, min(p, e0) + 1)
        b_map = b_map.combined([get(k) for k in b_add], [get(k) for k in b_rem])
        if dense:
            cache.clear()
        s0, p0, e0 = s, p, e
        peak_entries = max(peak_entries, len(a_map) + len(b_map))
        if binner is not None:
            maps_p, maps_f, sat = binner(a_map, b_map, poses[p], params[j])
        else:
            maps_p, maps_f, sat = bin_sample_plain(
                a_map, b_map, poses[p], params[j], grid, depth, dense=dense
            )
        saturated += sat
        writer.write(row, maps_p, maps_f)
        row += len(maps_p)
    return {
        "name": job.name,
        "samples": row - int(job.offset),
        "saturated_cells": saturated,
        "peak_map_entries": peak_entries,
        "peak_cached_frames": peak_cached,
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - cpu0,
    }
