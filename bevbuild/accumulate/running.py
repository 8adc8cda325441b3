"""How the stage's jobs run: the odometry of every sequence, and each split's accumulation as
soon as the odometry of its sequences is in, on one set of workers
(`bevbuild.executor.TaskQueue`).

Odometry comes first, longest sequence first: it cannot be cut, and a split waits for all
of its sequences. Accumulation is cut into runs of samples (`sample_phase.parts`) that fill
the workers while the last odometry runs and share the rest between them. What a run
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
    """What the stage ran: the odometry (`odometry_phase.Odometry`), the splits
    (`sample_phase.Split`, in the order asked), the sequences whose rows an earlier run had
    written, and each phase's seconds (they overlap)."""

    odometry: phase1.Odometry
    splits: list[phase2.Split]
    resumed: list[str]
    seconds: dict[str, float] = field(default_factory=dict)


def run_stage(ws, recipe, tax, logs, method, split_names, partial, pool, bars) -> Run:
    """Odometry of every sequence of `logs.names`, then every split of `split_names`, each
    accumulated into its store in `partial` once its sequences' poses are decided."""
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
        on_progress=lambda key, n: bars.advance(key[0], n),
        single_thread_blas=True,
    )
    frames = {}  # key -> the frames its bar counts (Ray: counted when the job completes)
    waiting = {s: set(recipe.splits[s]) - set(results) for s in split_names}
    splits: dict[str, phase2.Split] = {}
    split_of: dict[tuple, phase2.Split] = {}
    windows, dynamic = {}, {}
    resumed_parts: list[str] = []
    seconds = {"odometry": 0.0, "accumulate": 0.0}
    t_acc: float | None = None

    def decided() -> phase1.Odometry:
        """The odometry of the sequences done so far, in the order of `jobs`."""
        out = phase1.Odometry(results, resumed=resumed)
        for job in jobs:
            if job.name in results:
                entry, used = phase1.odometry_entry(results[job.name], method, cfg)
                out.entries[job.name] = entry
                if used is None:
                    out.excluded.append(job.name)
                else:
                    out.poses[job.name] = used
        return out

    def ready(split: str) -> None:
        """The split's sequences have their poses: its store, and its parts to the queue."""
        nonlocal t_acc
        odometry = decided()
        names = [n for n in recipe.splits[split] if n not in windows]
        w, d = phase2.sample_windows(ws, recipe, tax, names, odometry)
        windows.update(w)
        dynamic.update(d)
        (built,) = phase2.build_splits(
            ws, recipe, tax, method, logs.mode, [split], windows, dynamic, odometry, partial
        )
        splits[split] = built
        resumed_parts.extend(j.name for j in built.jobs if built.finished(j.name))
        todo_parts = built.todo
        t_acc = time.perf_counter() if t_acc is None and todo_parts else t_acc
        for part in todo_parts:
            key = ("accumulate", phase2.part_key(part), split)
            frames[key] = frame_span(part)
            split_of[key] = built
            bars.add("accumulate", "accumulate", frames[key])
            name = f"sequence {part.name!r} (rows {part.offset}-)"
            queue.add(Task(tasks.accumulate_task, part, key, name, priority=frames[key]))

    for job in sorted(todo, key=lambda j: -logs.metas[j.name]["frames"]):
        key = ("odometry", job.name)
        frames[key] = logs.metas[job.name]["frames"]
        bars.add("odometry", f"odometry ({method})", frames[key])
        name = f"sequence {job.name!r}"
        queue.add(Task(tasks.odometry_task, job, key, name, ODOMETRY_FIRST + frames[key]))
    jobs_by_name = {j.name: j for j in jobs}
    for split in split_names:
        if not waiting[split]:
            ready(split)
    for key, result in queue.run():
        if not queue.reports_progress:
            bars.advance(key[0], frames[key])
        if key[0] == "odometry":
            name = key[1]
            partial.save_odometry(jobs_by_name[name], result)  # kept until the splits are in
            results[name] = result
            seconds["odometry"] = time.perf_counter() - t0
            for split in split_names:
                if name in waiting[split]:
                    waiting[split].discard(name)
                    if not waiting[split]:
                        ready(split)
        else:
            # the part has written every one of its rows: now they are in the split
            built = split_of[key]
            built.done[key[1]] = {k: v for k, v in result.items() if k != "name"}
            partial.add(built.name, built.key, built.done)
            seconds["accumulate"] = time.perf_counter() - (t_acc or t0)
    return Run(decided(), [splits[s] for s in split_names], sorted(set(resumed_parts)), seconds)
