"""The stage's work: the two per-sequence tasks a worker runs, streaming over frames, and the
queue that runs both phases on one set of workers (`bevbuild.executor.TaskQueue`: in-process,
a spawn process pool, or Ray tasks).

`odometry_task` (phase 1) reads every sweep once, estimates poses and counts the labels the
dynamic filter is fit on. `accumulate_task` (phase 2) reads every sweep once more and adds
it to the fine world map; two rolling maps hold the past window up to the present (A, x)
and the future window after it (B), so x = bin(A) and x* = bin(A) + bin(B) (every cell
observed in x is observed in x*). Between two samples the frames that entered or left each
window are added or subtracted, so memory is bounded by the window and the cost of a sample
by the window's area.

`run_stage` runs odometry first, longest sequence first: it cannot be cut, and the
accumulation of a sequence waits for it. Accumulation is cut into runs of samples
(`samples.parts`) that fill the workers while the last odometry runs and share the rest
between them. What a run finished is kept in `resume.Partial` as it completes (a sequence's
odometry, a part's rows), so a run cut off anywhere resumes with the rest.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..taxonomy import rows_of
from .bev import FineMap
from .binning import CountsBinner, bin_sample_plain
from .ground_removal import registration_mask
from .inputs import SweepReader, max_range, mount_height, needs_deskew, sweep_period
from .odometry import (
    Odometry,
    OdometryJob,
    estimate_poses,
    odometry_jobs,
    relative_to_first,
    trajectory_errors,
)
from .samples import AccumulateJob, Staged, frame_span, part_key, sample_windows, stage_sequence
from .sweeps import fit_dynamic, sweep_map

Report = Callable[[int], None]
ODOMETRY_FIRST = 1e12  # odometry's priority over any accumulation (plus its frames)


# ---- phase 1: odometry --------------------------------------------------------------------


def odometry_task(job: OdometryJob, report: Report | None = None) -> dict[str, Any]:
    """Poses (estimated or ground truth), their errors, the label histogram and the dynamic
    filter of one log; `report(1)` per frame read."""
    from ..taxonomy import Taxonomy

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
    # transform gains nothing from more, and loses much when the cores are busy; same values
    with threadpool_limits(limits=1, user_api="blas"):
        return _accumulate(job, report)


def _accumulate(job: AccumulateJob, report: Report | None) -> dict[str, Any]:
    from ..dataset import MapWriter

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


# ---- the queue ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskPool:
    """Where the jobs run: `workers`, `executor` ("local" | "ray"), `ray_address` (as
    `bevbuild.executor.resolve_settings` gives them)."""

    workers: int
    executor: str
    ray_address: str | None


@dataclass
class Run:
    """What the stage ran: the odometry (`odometry.Odometry`), every sequence's rows of each
    split (`samples.Staged` by (split, sequence)), the dynamic filters, the sequences whose
    rows an earlier run had written, and each phase's seconds (they overlap)."""

    odometry: Odometry
    staged: dict[tuple[str, str], Staged]
    dynamic: dict[str, dict]
    resumed: list[str]
    seconds: dict[str, float] = field(default_factory=dict)


def run_stage(ctx, partial, pool: TaskPool, bars) -> Run:
    """Odometry of every sequence of the run `ctx` (`inputs.Context`); each sequence's rows of
    every split it is in, accumulated into their store in `partial` (`resume.Partial`) once its
    poses are decided; `bars` (`report.Bars`) count the frames done."""
    from ..atomic import clean_stale
    from ..executor import Task, TaskQueue

    logs = ctx.logs
    t0 = time.perf_counter()
    jobs = odometry_jobs(ctx.recipe, logs.names, ctx.logs_dir, ctx.method, len(ctx.tax))
    results, todo = partial.odometry(jobs)
    resumed = sorted(results)
    clean_stale(ctx.ws.bev)
    queue = TaskQueue(
        executor=pool.executor,
        workers=pool.workers,
        ray_address=pool.ray_address,
        on_progress=(lambda key, n: bars.advance(key[0], n)) if bars.enabled else None,
        single_thread_blas=True,
    )
    frames = {}  # key -> the frames its bar counts (Ray: counted when the job completes)
    staged: dict[tuple[str, str], Staged] = {}
    dynamic: dict[str, dict] = {}
    seconds = {"odometry": 0.0, "accumulate": 0.0}
    t_acc: float | None = None

    odometry = Odometry(results, resumed=resumed)

    def ready(name: str) -> None:
        """The sequence's poses are in: its rows of each split, and their parts to the queue."""
        nonlocal t_acc
        odometry.decide(name, ctx.method, ctx.cfg)
        sampled = sample_windows(ctx, name, odometry)
        if sampled is None:  # left out (its odometry was flagged)
            return
        windows, dynamic[name] = sampled
        for split in ctx.splits:
            if name not in ctx.recipe.splits[split]:
                continue
            rows = stage_sequence(ctx, partial, split, name, windows, dynamic[name], odometry)
            staged[(split, name)] = rows
            todo_parts = rows.todo
            t_acc = time.perf_counter() if t_acc is None and todo_parts else t_acc
            for part in todo_parts:
                key = ("accumulate", part_key(part), split)
                frames[key] = frame_span(part)
                bars.add("accumulate", "accumulate", frames[key])
                label = f"sequence {part.name!r} (rows {part.offset}-)"
                queue.add(Task(accumulate_task, part, key, label, priority=frames[key]))

    for job in sorted(todo, key=lambda j: -logs.metas[j.name]["frames"]):
        key = ("odometry", job.name)
        frames[key] = logs.metas[job.name]["frames"]
        bars.add("odometry", f"odometry ({ctx.method})", frames[key])
        label = f"sequence {job.name!r}"
        queue.add(Task(odometry_task, job, key, label, ODOMETRY_FIRST + frames[key]))
    jobs_by_name = {j.name: j for j in jobs}
    for name in logs.names:
        if name in results:
            ready(name)
    for key, result in queue.run():
        if not queue.reports_progress:
            bars.advance(key[0], frames[key])
        if key[0] == "odometry":
            name = key[1]
            partial.save_odometry(jobs_by_name[name], result)  # kept until the splits are in
            results[name] = result
            seconds["odometry"] = time.perf_counter() - t0
            ready(name)
        else:
            # the part has written every one of its rows: now they are in the sequence's store
            rows = staged[(key[2], result["name"])]
            rows.done[key[1]] = {k: v for k, v in result.items() if k != "name"}
            partial.add_parts(rows.split, rows.job.name, rows.key, rows.done)
            seconds["accumulate"] = time.perf_counter() - (t_acc or t0)
    # in the order of the jobs (odometry.json, the tables), not the order they completed in
    order = [j.name for j in jobs]
    odometry.entries = {n: odometry.entries[n] for n in order if n in odometry.entries}
    odometry.excluded = [n for n in order if n in odometry.excluded]
    resumed_rows = sorted({n for (_, n), st in staged.items() if st.resumed})
    return Run(odometry, staged, dynamic, resumed_rows, seconds)
