"""How the stage's jobs run: the odometry of every sequence, and the accumulation of each
sequence's rows as soon as its odometry is in, on one set of workers
(`bevbuild.executor.TaskQueue`).

Odometry comes first, longest sequence first: it cannot be cut, and the accumulation of a
sequence waits for it. Accumulation is cut into runs of samples (`sample_phase.parts`) that
fill the workers while the last odometry runs and share the rest between them. What a run
finished is kept in `resume.Partial` as it completes (a sequence's odometry, a part's rows),
so a run cut off anywhere resumes with the rest.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from . import odometry_phase as phase1
from . import sample_phase as phase2
from . import tasks
from .jobs import frame_span

ODOMETRY_FIRST = 1e12  # odometry's priority over any accumulation (plus its frames)


@dataclass(frozen=True)
class TaskPool:
    """Where the jobs run: `workers`, `executor` ("local" | "ray"), `ray_address` (as
    `bevbuild.executor.resolve_settings` gives them)."""

    workers: int
    executor: str
    ray_address: str | None


@dataclass
class Run:
    """What the stage ran: the odometry (`odometry_phase.Odometry`), every sequence's rows of
    each split (`sample_phase.Staged` by (split, sequence)), the dynamic filters, the
    sequences whose rows an earlier run had written, and each phase's seconds (they
    overlap)."""

    odometry: phase1.Odometry
    staged: dict[tuple[str, str], phase2.Staged]
    dynamic: dict[str, dict]
    resumed: list[str]
    seconds: dict[str, float] = field(default_factory=dict)


def run_stage(ws, recipe, tax, logs, method, split_names, partial, pool, bars) -> Run:
    """Odometry of every sequence of `logs.names`; each sequence's rows of every split of
    `split_names` it is in, accumulated into their store in `partial` once its poses are
    decided."""
    from ..atomic import clean_stale
    from ..executor import Task, TaskQueue

    cfg = recipe.accumulate
    t0 = time.perf_counter()
    jobs = phase1.odometry_jobs(
        recipe, logs.names, Path(ws.root).absolute() / "logs", method, len(tax)
    )
    results, todo = partial.odometry(jobs)
    resumed = sorted(results)
    clean_stale(ws.bev)
    queue = TaskQueue(
        executor=pool.executor,
        workers=pool.workers,
        ray_address=pool.ray_address,
        on_progress=(lambda key, n: bars.advance(key[0], n)) if bars.enabled else None,
        single_thread_blas=True,
    )
    frames = {}  # key -> the frames its bar counts (Ray: counted when the job completes)
    staged: dict[tuple[str, str], phase2.Staged] = {}
    windows, dynamic = {}, {}
    seconds = {"odometry": 0.0, "accumulate": 0.0}
    t_acc: float | None = None

    odometry = phase1.Odometry(results, resumed=resumed)

    def decide(name: str) -> None:
        """The poses of a sequence whose odometry is in (or that it is left out)."""
        entry, used = phase1.odometry_entry(results[name], method, cfg)
        odometry.entries[name] = entry
        if used is None:
            odometry.excluded.append(name)
        else:
            odometry.poses[name] = used

    def ready(name: str) -> None:
        """The sequence's poses are in: its rows of each split, and their parts to the queue."""
        nonlocal t_acc
        decide(name)
        w, d = phase2.sample_windows(ws, recipe, tax, [name], odometry)
        if name not in w:  # left out (its odometry was flagged)
            return
        windows.update(w)
        dynamic.update(d)
        for split in split_names:
            if name not in recipe.splits[split]:
                continue
            rows = phase2.stage_sequence(
                ws, split, name, recipe, tax, logs.mode, windows, dynamic, odometry, partial
            )
            staged[(split, name)] = rows
            todo_parts = rows.todo
            t_acc = time.perf_counter() if t_acc is None and todo_parts else t_acc
            for part in todo_parts:
                key = ("accumulate", phase2.part_key(part), split)
                frames[key] = frame_span(part)
                bars.add("accumulate", "accumulate", frames[key])
                label = f"sequence {part.name!r} (rows {part.offset}-)"
                queue.add(Task(tasks.accumulate_task, part, key, label, priority=frames[key]))

    for job in sorted(todo, key=lambda j: -logs.metas[j.name]["frames"]):
        key = ("odometry", job.name)
        frames[key] = logs.metas[job.name]["frames"]
        bars.add("odometry", f"odometry ({method})", frames[key])
        label = f"sequence {job.name!r}"
        queue.add(Task(tasks.odometry_task, job, key, label, ODOMETRY_FIRST + frames[key]))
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
