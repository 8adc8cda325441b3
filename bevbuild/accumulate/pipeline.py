"""Per-sequence work, streaming over frames: odometry (phase 1) and accumulation (phase 2).

Phase 1 reads every sweep once, estimates poses and counts the labels the dynamic filter is
fit on. Phase 2 reads every sweep once more and adds it to the fine world map; two rolling
maps hold the past window up to the present (A, x) and the future window after it (B), so
x = bin(A) and x* = bin(A) + bin(B) (every cell observed in x is observed in x*). Between two
samples the frames that entered or left each window are added or subtracted, so memory is
bounded by the window and the cost of a sample by the window's area.

Tasks are plain functions of picklable dicts, one sequence each, run by bevbuild.executor
(in-process, a spawn process pool, or Ray tasks). `Partial` keeps what a run finished until
its splits are complete, so a rerun after an interruption does only what is missing.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..hashing import short
from . import augment as aug
from .bev import (
    FineMap,
    bin_counts,
    bin_sums,
    cell_index_xy,
    key_labels,
    to_uint16,
    world_to_ego_xy,
)
from .odometry import deskew_points, estimate_poses, relative_to_first, trajectory_errors

Report = Callable[[int], None]


# ---- sensor facts a log may or may not state ------------------------------------------------


def mount_height(meta: dict, first_xyz: np.ndarray | None) -> float:
    """Sensor height above the ground: meta.json's sensor.mount_height_m, else estimated from
    the first sweep as minus the 5th percentile of z within 3-20 m horizontal range."""
    value = (meta.get("sensor") or {}).get("mount_height_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 1.73
    r = np.hypot(first_xyz[:, 0], first_xyz[:, 1])
    z = first_xyz[(r > 3) & (r < 20), 2]
    return float(-np.percentile(z, 5)) if len(z) else 1.73


def sweep_period(meta: dict, timestamps: np.ndarray) -> float:
    """Seconds per sweep: the median timestamp step, else 1 / sensor.rate_hz, else 0.1."""
    steps = np.diff(timestamps)
    steps = steps[steps > 0]
    if len(steps):
        return float(np.median(steps))
    return 1.0 / float((meta.get("sensor") or {}).get("rate_hz") or 10.0)


def needs_deskew(meta: dict, setting: bool | None) -> bool:
    """The recipe's `deskew`, or (unset) whether the log says its sweeps are raw."""
    if setting is not None:
        return bool(setting)
    return (meta.get("sensor") or {}).get("motion_compensated") is False


def max_range(meta: dict, first_xyz: np.ndarray | None) -> float:
    value = (meta.get("sensor") or {}).get("max_range_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 80.0
    return float(np.linalg.norm(first_xyz, axis=1).max())


# ---- phase 1: odometry ---------------------------------------------------------------------


def odometry_task(job: dict[str, Any], report: Report | None = None) -> dict[str, Any]:
    """Poses (estimated or ground truth), their errors, and the label histogram of one log.

    job: name, log, method ("kiss-icp" | "open3d" | "gt"), threads, deskew (bool | None),
    num_classes,
    taxonomy (name, for index_of), embeddings (path or None).
    """
    from ..logs import LogReader
    from ..taxonomy import Taxonomy

    reader = LogReader(job["log"])
    t0 = time.perf_counter()
    first = reader[0].xyz if len(reader) else None
    mount = mount_height(reader.meta, first)
    rng_max = max_range(reader.meta, first)
    tax = Taxonomy.load(job["taxonomy"], job.get("embeddings"))
    lookup = tax.index_of(np.arange(int(tax.ids.max()) + 2))
    if reader.embedding_dim is not None:
        lookup = None
    select = registration_mask(tax, lookup)
    hist = np.zeros(job["num_classes"], np.int64) if lookup is not None else None

    def count(frame) -> None:
        if hist is not None:
            rows = lookup[np.minimum(frame.label, len(lookup) - 1)]
            _check_labels(reader, frame.frame, frame.label, rows, tax)
            hist[:] += np.bincount(rows, minlength=len(hist))
        if report is not None:
            report(1)

    out: dict[str, Any] = {
        "name": job["name"],
        "frames": len(reader),
        "frame_ids": reader.frame_ids,
        "has_gt": bool(reader.has_poses),
        "gt": reader.poses if reader.has_poses else None,
        "mount_height_m": mount,
        "max_range_m": rng_max,
        "deskew": needs_deskew(reader.meta, job.get("deskew")),
        "period_s": sweep_period(reader.meta, reader.timestamps),
        "estimate": None,
        "errors": None,
    }
    if job["method"] == "gt":
        if hist is not None:
            _label_histogram(reader, lookup, hist, tax)
        if report is not None:
            report(len(reader))
    else:
        est = estimate_poses(
            reader,
            job["method"],
            rng_max,
            mount,
            threads=job.get("threads", 1),  # one thread: deterministic poses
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
            enabled=job["filter_dynamic"],
            max_per_class=job["max_per_class"],
            seed=job["seed"],
        )
    return out


def registration_mask(tax, lookup: np.ndarray | None):
    """The points to register: not of a class that is a member of `ground` or `drivable`
    (by label, or for an open-vocabulary point by its most similar class h*); None (the
    geometric test) when the taxonomy has no such class."""
    ground = tax.membership("ground") | tax.membership("drivable")
    if not ground.any():
        return None
    table = tax.embedding_table.astype(np.float32)

    def select(frame) -> np.ndarray:
        if lookup is not None:
            rows = lookup[np.minimum(frame.label, len(lookup) - 1)]
            return (rows < 0) | ~ground[np.maximum(rows, 0)]
        return ~ground[(frame.embedding.astype(np.float32) @ table.T).argmax(axis=1)]

    return select


def _label_histogram(reader, lookup: np.ndarray, hist: np.ndarray, tax) -> None:
    """Label counts from the label column alone, one row group at a time."""
    pf = reader._pf
    frame_of = {rg: frame for frame, rg in reader._row_group_of.items()}
    for rg in range(pf.metadata.num_row_groups):
        labels = pf.read_row_group(rg, columns=["label"]).column("label").to_numpy()
        rows = lookup[np.minimum(labels, len(lookup) - 1)]
        _check_labels(reader, frame_of.get(rg, -1), labels, rows, tax)
        hist += np.bincount(rows, minlength=len(hist))


def _check_labels(reader, frame: int, labels: np.ndarray, rows: np.ndarray, tax) -> None:
    """Every label of a frame is a class of the taxonomy (validate's check), else one line."""
    if rows.size and rows.min() < 0:
        from ..errors import BevbuildError
        from ..log_checks import label_problem

        what = label_problem(frame, labels, lambda ids: rows >= 0)
        raise BevbuildError(f"{what} {tax.name!r}", reader.path / "points.parquet")


def fit_dynamic(
    tax, histogram: np.ndarray | None, *, enabled: bool, max_per_class: int, seed: int
) -> dict:
    """τ of the `dynamic` filter: the fit-thresholds logistic regression of cos(h, e_dynamic)
    against membership of `dynamic`, on the log's points (their classes' h*); on the taxonomy's
    classes, one sample each, where the log lacks members or non-members (or has no labels).
    """
    from threadpoolctl import threadpool_limits

    from ..thresholds import fit_logistic_threshold

    num = len(tax)
    member = tax.membership("dynamic")
    out = {"enabled": bool(enabled), "tau": None, "keep": np.ones(num, bool)}
    if not enabled or not member.any() or member.all():
        out["enabled"] = False
        return out
    sims = tax.embedding_table @ tax.query_embedding("dynamic")
    limit = max_per_class
    # one BLAS thread: the fit's sums then add up in one order, so τ is the same to the last
    # bit whichever process (a pool worker, a Ray task, this one) fits it
    with threadpool_limits(limits=1, user_api="blas"):
        if histogram is not None and histogram[member].sum() and histogram[~member].sum():
            rng = np.random.default_rng(seed)
            counts = np.zeros(num, np.int64)
            for side in (member, ~member):
                h = np.where(side, histogram, 0)
                if h.sum() > limit:  # the same draw as sampling points without replacement
                    h = rng.multivariate_hypergeometric(h, limit)
                counts += h
            fit = fit_logistic_threshold(
                np.repeat(sims, counts), np.repeat(member, counts), max_per_class=limit, seed=seed
            )
            out["fit_on"] = "points"
        else:
            fit = fit_logistic_threshold(sims, member, max_per_class=limit, seed=seed)
            out["fit_on"] = "classes"
    out.update({k: float(getattr(fit, k)) for k in ("tau", "w", "b", "balanced_accuracy")})
    out["keep"] = ~(sims > fit.tau)
    out["dropped_classes"] = [
        c.name for c, k in zip(tax.classes, out["keep"], strict=True) if not k
    ]
    return out


# ---- phase 2: accumulation -----------------------------------------------------------------


@dataclass
class Grid:
    size: int
    resolution: float
    fine: float  # fine map cell (m)

    @property
    def span(self) -> float:
        return self.size * self.resolution


def accumulate_task(job: dict[str, Any], report: Report | None = None) -> dict[str, Any]:
    """Accumulate one sequence's samples and write them into its split's store.

    job: log, store, offset, poses (N, 4, 4), present/start/end (S,), augmentation
    (S, copies, 6), grid, resolution, fine, mount_height, max_height, mode ("counts" |
    "dense"), keep (C,) bool per class (counts) or dynamic (D,) query + tau (dense), lookup.
    """
    from ..dataset import MapWriter
    from ..logs import LogReader

    t0, cpu0 = time.perf_counter(), time.process_time()
    reader = LogReader(job["log"])
    writer = MapWriter(job["store"])
    grid = Grid(job["grid"], job["resolution"], job["fine"])
    poses = np.asarray(job["poses"])
    present, start, end = (np.asarray(job[k], np.int64) for k in ("present", "start", "end"))
    params = np.asarray(job["augmentation"], np.float32)
    dense = job["mode"] == "dense"
    dim = len(job["dynamic"]) if dense else None
    cache: dict[int, FineMap] = {}
    loaded = -1
    a_map, b_map = FineMap.empty(grid.fine, dim), FineMap.empty(grid.fine, dim)
    s0, p0, e0 = 0, -1, -1
    row = int(job["offset"])
    saturated = 0
    peak_entries = peak_cached = 0

    def frame_map(k: int) -> FineMap:
        delta = None
        if job.get("deskew"):  # motion over this sweep: to the next pose (or the last)
            a, b = (k, k + 1) if k + 1 < len(poses) else (k - 1, k)
            delta = np.linalg.inv(poses[a]) @ poses[b] if a >= 0 else np.eye(4)
        return _frame_map(reader[k], poses[k], job, grid, delta)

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
        maps_p, maps_f, sat = _bin_sample(a_map, b_map, poses[p], params[j], grid, job, dense)
        saturated += sat
        writer.write(row, maps_p, maps_f)
        row += len(maps_p)
    if report is not None and loaded + 1 < len(reader):
        report(len(reader) - loaded - 1)
    return {
        "name": job["name"],
        "samples": row - int(job["offset"]),
        "saturated_cells": saturated,
        "peak_map_entries": peak_entries,
        "peak_cached_frames": peak_cached,
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - cpu0,
    }


def _frame_map(frame, pose: np.ndarray, job: dict, grid: Grid, delta=None) -> FineMap:
    """One sweep's filtered points as a fine world map (deskewed by `delta` if given)."""
    xyz = frame.xyz
    if delta is not None and len(xyz):
        xyz = deskew_points(xyz, frame.t, delta, job["period_s"])
    keep = xyz[:, 2] + job["mount_height"] <= job["max_height"]
    label = emb = None
    if job["mode"] == "counts":
        lookup = job["lookup"]
        rows = lookup[np.minimum(frame.label, len(lookup) - 1)]
        keep &= rows >= 0
        keep[keep] = np.asarray(job["keep"])[rows[keep]]
        label = rows[keep]
    else:
        e = frame.embedding[keep].astype(np.float32)
        norm = np.linalg.norm(e, axis=1)
        e = np.divide(e, norm[:, None], out=np.zeros_like(e), where=norm[:, None] > 0)
        if job.get("tau") is not None:
            static = e @ np.asarray(job["dynamic"], np.float32) <= job["tau"]
            static &= norm > 0
        else:
            static = norm > 0
        keep[keep] = static
        emb = e[static]
    world = xyz[keep].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return FineMap.from_points(world[:, :2], grid.fine, label=label, emb=emb)


def _view_radius(params: np.ndarray, span: float) -> float:
    """Radius around the ego beyond which no point of any copy can land in the grid."""
    half_diag = span / 2 * np.sqrt(2)
    warp = np.abs(params[:, 4:6]).max(initial=0) * np.sqrt(2)
    shift = np.hypot(params[:, 1], params[:, 2]).max(initial=0)
    zoom = params[:, 3].min(initial=1)
    return float((half_diag + warp) / zoom + shift + 1e-6)


def _bin_sample(a_map, b_map, pose, params, grid: Grid, job, dense: bool):
    """Both maps of every copy of one sample: (present, future, saturated cells)."""
    radius = _view_radius(params, grid.span)
    parts = []
    for m in (a_map, b_map):
        x, y = world_to_ego_xy(*m.centroid_xy(), pose)
        near = x * x + y * y <= radius * radius
        parts.append(
            (
                x[near],
                y[near],
                m.count[near].astype(np.float64 if dense else np.uint32),
                None if dense else key_labels(m.keys[near]),
                m.emb[near] if dense else None,
            )
        )
    n, size = len(params), grid.size
    depth = len(job["dynamic"]) if dense else job["num_classes"]
    dtype = np.float16 if dense else np.uint16
    presents = np.empty((n, size, size, depth), dtype)
    futures = np.empty_like(presents)
    saturated = 0
    # augmented copies move points anyway: float32 is precise enough there (1e-5 m at 100 m)
    parts32 = [(x.astype(np.float32), y.astype(np.float32), *rest) for x, y, *rest in parts]
    for c, copy in enumerate(params):
        if aug.is_identity(copy):
            cells = [cell_index_xy(x, y, size, grid.resolution) for x, y, *_ in parts]
        elif size % 2 == 0:
            cells = [
                aug.augmented_cells(x, y, copy, grid.span, size, grid.resolution)
                for x, y, *_ in parts32
            ]
        else:
            cells = [
                cell_index_xy(*aug.apply_xy(x, y, copy, grid.span), size, grid.resolution)
                for x, y, *_ in parts32
            ]
        (_, _, wa, la, ea), (_, _, wb, lb, eb) = parts
        if dense:
            sa, na = bin_sums(cells[0], ea, wa, size)
            sb, nb = bin_sums(cells[1], eb, wb, size)
            presents[c] = _unit(sa, na)
            futures[c] = _unit(sa + sb, na + nb)
        else:
            counts_a = bin_counts(cells[0], la, wa, size, job["num_classes"])
            counts_f = bin_counts(cells[1], lb, wb, size, job["num_classes"], out=counts_a)
            presents[c], sat_p = to_uint16(counts_a)
            futures[c], sat_f = to_uint16(counts_f)
            saturated += sat_p + sat_f
    return presents, futures, saturated


def _unit(sums: np.ndarray, n: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(sums, axis=-1, keepdims=True)
    ok = (norm > 0) & (n[..., None] > 0)
    return np.divide(sums, norm, out=np.zeros_like(sums), where=ok).astype(np.float16)


# ---- running tasks -------------------------------------------------------------------------


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _call(unit) -> dict:
    """One task wherever it runs: (task function, job, progress channel or None)."""
    fn, job, channel = unit
    key = job["name"]

    def report(n: int) -> None:
        channel.put((key, n))

    return fn(job, report if channel is not None else None)


def run_tasks(
    fn: Callable[[dict, Report | None], dict],
    jobs: list[dict],
    *,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    on_progress: Callable[[str, int], None] | None = None,
    frames: dict[str, int] | None = None,
) -> Iterator[tuple[int, dict]]:
    """Yield (index, fn(job)) for every job as it completes (bevbuild.executor.run_units):
    in-process for 1 worker, a spawn process pool of `workers`, or a Ray task each.
    `on_progress(name, n)` as frames are done; Ray tasks cannot report, so a job's
    `frames[name]` count when it completes."""
    from ..executor import in_process, progress_channel, run_units

    pool = executor == "local" and not in_process(executor, workers, len(jobs))
    # one BLAS thread per worker process (spawned children read this environment at start):
    # `workers` processes already use the cores. (Ray sets it for its tasks.)
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    if pool:
        os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        with progress_channel(
            on_progress, executor=executor, workers=workers, units=len(jobs)
        ) as channel:
            units = [(fn, job, channel) for job in jobs]
            for i, result in run_units(
                _call,
                units,
                executor=executor,
                workers=workers,
                ray_address=ray_address,
                names=[f"sequence {job['name']!r}" for job in jobs],
            ):
                if channel is None and on_progress is not None and frames:
                    on_progress(jobs[i]["name"], frames.get(jobs[i]["name"], 0))
                yield i, result
    finally:
        if pool:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


# ---- resuming an interrupted run -----------------------------------------------------------


def digest(obj: Any) -> str:
    """A short hash of nested dicts, lists, numpy arrays and scalars: what a job is made of."""
    h = hashlib.sha256()

    def feed(o: Any) -> None:
        if isinstance(o, dict):
            h.update(b"{")
            for k in sorted(o):
                h.update(repr(k).encode() + b":")
                feed(o[k])
            h.update(b"}")
        elif isinstance(o, list | tuple):
            h.update(b"[")
            for v in o:
                feed(v)
            h.update(b"]")
        elif isinstance(o, np.ndarray):
            a = np.ascontiguousarray(o)
            h.update(f"<{a.dtype.str}{a.shape}>".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(o).encode() + b",")

    feed(obj)
    return short(h)


def _log_identity(job: dict) -> dict:
    """The job without where it writes or how many threads it uses, plus the identity of
    its log (sizes and mtimes of its files) and of the software."""
    from .. import __version__
    from ..content import fingerprint

    kept = {k: v for k, v in job.items() if k not in ("store", "threads")}
    return {"job": kept, "log": fingerprint(Path(job["log"])), "version": __version__}


class Partial:
    """`WORKSPACE/bev/.partial/`: what a run of accumulate finished before it was cut off, kept
    until its splits are complete, so a rerun does only what is missing.

    - `odometry/<sequence>.npz`: the phase-1 result of a sequence, with the digest of its job
      and log (bevbuild.npz_tree: JSON and plain arrays, read without pickle, so a file
      planted there cannot run code; one that is not a tree of this job is recomputed);
    - `<split>.zarr`: the split's store while it is built (the final layout; renamed into
      place when every sequence is in) and `<split>.json`: the digest of its layout and the
      results of the sequences whose rows are completely written.

    A digest that differs (another recipe, another log, another version) starts that part
    afresh; `finish` removes what a complete run used.
    """

    def __init__(self, bev: str | Path):
        self.root = Path(bev).absolute() / ".partial"

    # -- phase 1 --

    def _odometry_path(self, name: str) -> Path:
        return self.root / "odometry" / f"{name}.npz"

    def odometry(self, jobs: list[dict]) -> tuple[dict[str, dict], list[dict]]:
        """({name: result} of the jobs an earlier run finished, the jobs still to run)."""
        from ..npz_tree import NotATree, read_tree

        self._drop_legacy()
        done, todo = {}, []
        for job in jobs:
            path = self._odometry_path(job["name"])
            saved = None
            if path.is_file():
                try:
                    saved = read_tree(path)
                except NotATree:
                    saved = None
            if (
                isinstance(saved, dict)
                and saved.get("key") == digest(_log_identity(job))
                and isinstance(saved.get("result"), dict)
                and saved["result"].get("name") == job["name"]
            ):
                done[job["name"]] = saved["result"]
            else:
                todo.append(job)
        return done, todo

    def save_odometry(self, job: dict, result: dict) -> None:
        from ..npz_tree import write_tree

        write_tree(
            self._odometry_path(job["name"]), {"key": digest(_log_identity(job)), "result": result}
        )

    def _drop_legacy(self) -> None:
        """Remove, unread, the pickles of older versions (`odometry/*.pkl`)."""
        folder = self.root / "odometry"
        if folder.is_dir():
            for path in folder.glob("*.pkl"):
                path.unlink(missing_ok=True)

    # -- phase 2 --

    def store(self, split: str) -> Path:
        return self.root / f"{split}.zarr"

    def _manifest(self, split: str) -> Path:
        return self.root / f"{split}.json"

    @staticmethod
    def layout_key(layout: dict, jobs: list[dict]) -> str:
        """The digest of a split's store (its shape, per-sample arrays) and of its jobs."""
        return digest({"layout": layout, "jobs": [_log_identity(j) for j in jobs]})

    def resume(self, split: str, key: str) -> dict[str, dict] | None:
        """{sequence: result} of the sequences already in the split's store if it was begun
        with this key; else None, with any other store of the split removed."""
        import json

        from ..atomic import remove

        try:
            state = json.loads(self._manifest(split).read_text())
        except (OSError, ValueError):
            state = None
        if isinstance(state, dict) and state.get("key") == key and self.store(split).is_dir():
            return dict(state.get("done", {}))
        remove(self._manifest(split))
        remove(self.store(split))
        return None

    def begin(self, split: str, key: str) -> None:
        """Record that the split's store is created (call once it is, arrays and all)."""
        self._write(split, key, {})

    def add(self, split: str, key: str, done: dict[str, dict]) -> None:
        """Record the sequences whose rows are completely written."""
        self._write(split, key, done)

    def _write(self, split: str, key: str, done: dict) -> None:
        from ..atomic import write_json

        write_json(self._manifest(split), {"key": key, "done": done})

    def publish(self, split: str, dest: str | Path) -> None:
        """Move the complete store to `dest` (replacing what is there), forget its manifest."""
        from ..atomic import remove

        dest = Path(dest)
        old = None
        if dest.exists():
            old = dest.with_name(f".{dest.name}.tmp-old-{os.getpid()}")  # clean_stale's pattern
            dest.rename(old)
        self.store(split).rename(dest)
        if old is not None:
            remove(old)
        remove(self._manifest(split))

    def finish(self, sequences: list[str]) -> None:
        """Drop the odometry of `sequences` (their splits are complete) and empty folders."""
        for name in sequences:
            self._odometry_path(name).unlink(missing_ok=True)
        self._drop_legacy()
        for d in (self.root / "odometry", self.root):
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty: another split's partial work stays
