"""`generate_world`, the stage: the recipe's sequences of the procedural world, as bevbuild-log/1
logs in WORKSPACE/logs/, one job per sequence.

Which sequences (sequences.py) -> keep the logs already complete (kept_logs.py) -> generate
the others (`generate_sequence`, sequence.py), each a job run by the executor, a long one cut
into parts where that keeps the workers busy (parts.py: the parts staged in a hidden folder
beside the logs, the job that writes the log appending them), with a progress bar per
sequence -> the closing table (summary.py).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import BevbuildError
from ..recipe import Recipe, SensorConfig, SequenceSpec
from .sequence import FIGURE_NAME, generate_part, generate_sequence, generator_config

__all__ = [
    "PartJob",
    "SequenceJob",
    "generate_sequence",
    "generate_world",
    "run_sequence",
]


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to generate, wherever it runs: its spec, the sensor and the log folder
    (absolute: a Ray worker does not run in this directory). `stop` and `staged`: it
    generates frames [0, stop) and appends the staged parts (`PartJob`'s folders, in frame
    order), waiting for each until it is complete."""

    spec: SequenceSpec
    sensor: SensorConfig
    path: Path
    cast_ahead: bool | None = None  # None: where the process has a spare core (casting.py)
    stop: int | None = None
    staged: tuple[Path, ...] = ()


@dataclass(frozen=True)
class PartJob:
    """Frames [first, stop) of a sequence, into the staging folder `path` (absolute)."""

    spec: SequenceSpec
    sensor: SensorConfig
    path: Path
    first: int
    stop: int
    cast_ahead: bool | None = None


def run_sequence(job: SequenceJob, report: Callable[[int], None] | None) -> dict:
    """One job: `generate_sequence`, reporting frames done every 10 frames and at the end."""
    stop = job.spec.frames if job.stop is None else job.stop
    kwargs = {"cast_ahead": job.cast_ahead}
    if job.stop is not None:
        kwargs.update(stop=job.stop, staged=job.staged)
    if report is None:
        return generate_sequence(job.spec, job.sensor, job.path, **kwargs)

    def on_frame(done: int) -> None:
        if done % 10 == 0 or done == stop:
            report(done)

    return generate_sequence(job.spec, job.sensor, job.path, on_frame=on_frame, **kwargs)


def run_part(job: PartJob, report: Callable[[int], None] | None) -> dict:
    """One part: `generate_part`, reporting as `run_sequence`; where it fails, a marker
    beside its folder tells the job waiting for it (`staging.failed_marker`)."""
    from .staging import failed_marker

    n = job.stop - job.first

    def on_frame(done: int) -> None:
        if report is not None and (done % 10 == 0 or done == n):
            report(done)

    try:
        return generate_part(
            job.spec, job.sensor, job.path, job.first, job.stop,
            on_frame=on_frame, cast_ahead=job.cast_ahead,
        )  # fmt: skip
    except BaseException:
        with contextlib.suppress(OSError):
            job.path.parent.mkdir(parents=True, exist_ok=True)
            failed_marker(job.path).touch()
        raise


def generate_world(
    ws,
    recipe: Recipe,
    *,
    sequences: Sequence[SequenceSpec | str] | None = None,
    workers: int | None = None,
    executor: str | None = None,
    ray_address: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> list[dict]:
    """Write WORKSPACE/logs/<name>/ for each sequence (default: the recipe's); one summary
    dict per sequence, in the order given. One job per sequence, a long one cut into parts
    where that keeps the workers busy (parts.py; the same bytes), run by `executor`
    (default the recipe's: local, `workers` processes; or ray). A sequence whose log is
    already complete and current (`complete_log`) is kept (summary `kept`), unless `force`,
    so a rerun after an interruption generates only what is missing."""
    from ..atomic import clean_stale
    from ..executor import resolve_settings, session
    from .memory import check_bounds, check_fits

    cfg = recipe.world
    specs = resolve_sequences(recipe, sequences)
    workers, executor, ray_address = resolve_settings(cfg, workers, executor, ray_address)
    sensor = cfg.sensor
    check_bounds(sensor, specs, recipe.source)
    if executor == "local":  # (Ray's jobs run in its nodes' memory)
        check_fits(sensor, specs, workers, recipe.source)  # before anything is written
    with session(executor, workers, ray_address):  # Ray reached before anything is written
        check_writable(ws.logs)
        clean_stale(ws.logs)
        results: list[dict | None] = [None] * len(specs)
        if not force:
            for i, spec in enumerate(specs):
                results[i] = complete_log(ws.log(spec.name), spec, sensor)
        todo = [i for i, r in enumerate(results) if r is None]
        try:
            run = {"executor": executor, "workers": workers, "ray_address": ray_address}
            _generate(ws, specs, sensor, todo, results, run, progress)
        except OSError as exc:
            raise BevbuildError(f"cannot write the logs: {exc}", ws.logs) from None
        finally:
            clean_stale(ws.logs)
    recipe.write_resolved(ws.logs)
    if progress:
        print_summary(results)
    return results  # type: ignore[return-value]


def _generate(ws, specs, sensor, todo, results, run: dict, progress: bool) -> None:
    """Generate the sequences `todo` (indices into specs) on a `TaskQueue` (`run`'s executor,
    workers and Ray address), filling in their `results` as they complete; a long sequence
    is cut into parts where parts.py's plan says so. A bar per sequence, moved every 5 frames
    and at the end: the frames its jobs have done."""
    from ..atomic import _tmp_sibling
    from ..executor import Task, TaskQueue, in_process
    from ..progress import bar
    from . import parts as parts_plan
    from .casting import spare_cores

    executor, workers = run["executor"], run["workers"]
    # a local pool queues a writing job with the others (it waits for a part it reaches: the
    # parts are dispatched first, so each has started by then); Ray, once its parts are done
    wait = executor == "local"
    plans = parts_plan.plan_parts([specs[i].frames for i in todo], workers, wait)
    n_jobs = sum(1 + len(p.cuts) for p in plans)
    serial = in_process(executor, workers, n_jobs)  # the sequences in the order given
    if serial:
        plans = [parts_plan.Plan(p.frames) for p in plans]  # nothing runs beside a job
        n_jobs = len(plans)
    # a sequence casts one sweep ahead in a second process only where cores are left over
    # once every job running at once has one (on 2 cores: a job alone); Ray tasks share
    # their node's cores as a local pool does, and cast in-process
    concurrent = max(1, min(workers, n_jobs))
    ahead = executor == "local" and spare_cores() >= 2 * concurrent
    queue = TaskQueue(
        executor=executor,
        workers=1 if serial else workers,
        ray_address=run["ray_address"],
        on_progress=(lambda key, done: report(key, done)) if progress else None,
    )
    heads: dict[int, Task] = {}  # sequence k -> its writing job, queued once its parts are
    parts_left: dict[int, int] = {}
    seconds: dict[int, float] = {}
    for k, (i, plan) in enumerate(zip(todo, plans, strict=True)):
        spec, path = specs[i], ws.log(specs[i].name).absolute()
        name = f"sequence {spec.name!r}"
        staging = _tmp_sibling(path.with_name(f"{spec.name}.parts"))
        staged = tuple(staging / f"part-{a:06d}" for a, _ in plan.parts)
        for (a, b), cost in zip(plan.parts, plan.part_costs(), strict=True):
            job = PartJob(spec, sensor, staging / f"part-{a:06d}", a, b, ahead)
            priority = parts_plan.PART_PRIORITY + cost  # as parts.simulate queues them
            queue.add(Task(run_part, job, ("part", k, a), f"{name} (frames {a}-{b - 1})", priority))
        stop = plan.stop if plan.cuts else None
        job = SequenceJob(spec, sensor, path, ahead, stop, staged)
        priority = -k if serial else plan.head_cost()
        heads[k] = Task(run_sequence, job, ("sequence", k), name, priority)
        parts_left[k] = len(plan.cuts)
        if wait or not plan.cuts:
            queue.add(heads.pop(k))

    with bar(progress) as frames_bar:
        tasks = [frames_bar.add_task(f"{s.name} ({s.scenario})", total=s.frames) for s in specs]
        done_frames: dict[int, dict[tuple, int]] = {k: {} for k in range(len(todo))}
        lock = threading.Lock()  # reports come in a thread of their own (a local pool)

        def show(k: int, key: tuple, done: int) -> None:
            with lock:
                done_frames[k][key] = done
                total = sum(done_frames[k].values())
            frames_bar.update(tasks[todo[k]], completed=total)

        def report(key: tuple, done: int) -> None:
            if done % 5 == 0 or done == _frames_of(key):
                show(key[1], key, done)

        def _frames_of(key: tuple) -> int:
            plan = plans[key[1]]
            if key[0] == "sequence":
                return plan.stop
            return dict(plan.parts)[key[2]] - key[2]

        for i, r in enumerate(results):
            if r is not None:
                frames_bar.update(tasks[i], completed=specs[i].frames)
        for key, summary in queue.run():
            k = key[1]
            seconds[k] = seconds.get(k, 0.0) + summary["seconds"]
            show(k, key, _frames_of(key))
            if key[0] == "part":
                parts_left[k] -= 1
                if parts_left[k] == 0 and k in heads:  # (Ray) its parts are all done
                    queue.add(heads.pop(k))
                if results[todo[k]] is not None:  # (the log's job came in first)
                    results[todo[k]]["seconds"] = seconds[k]
            else:  # the sequence's log is complete: its seconds are all its jobs'
                summary["seconds"] = seconds[k]
                results[todo[k]] = summary
                _remove_staging(summary["path"])


def _remove_staging(path: str) -> None:
    """The staged parts of the sequence at `path`, appended to its log: removed."""
    from ..atomic import remove

    log = Path(path)
    for folder in log.parent.glob(f".{log.name}.parts.tmp-*"):
        remove(folder)


# ---- which sequences, and the logs already complete ----


def default_sequences(recipe: Recipe) -> list[SequenceSpec]:
    return list(recipe.world.sequences) or [SequenceSpec(name="town-000", seed=recipe.seed)]


def resolve_sequences(
    recipe: Recipe, sequences: Sequence[SequenceSpec | str] | None
) -> list[SequenceSpec]:
    """The specs to build: the recipe's, the named ones of them, or the given specs."""
    known = {s.name: s for s in default_sequences(recipe)}
    if sequences is None:
        specs = list(known.values())
    else:
        specs = []
        for s in sequences:
            if isinstance(s, SequenceSpec):
                specs.append(s)
            elif s in known:
                specs.append(known[s])
            else:
                raise BevbuildError(
                    f"no sequence {s!r} in the recipe (it has: {', '.join(known) or 'none'})",
                    recipe.source,
                )
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BevbuildError(f"sequence names must be unique: {', '.join(dup)}", recipe.source)
    return specs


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


# ---- the closing table ----


def print_summary(results: list[dict]) -> None:
    """The closing table: frames, points, distance, label histogram and seconds per sequence
    ("kept": a complete log from an earlier run)."""
    from rich.table import Table

    from ..progress import console

    table = Table(title="generate-world", title_justify="left")
    table.add_column("sequence")
    table.add_column("scenario")
    for col in ("frames", "points", "metres"):
        table.add_column(col, justify="right")
    table.add_column("labels, % of points", ratio=1)
    table.add_column("s", justify="right")
    for r in results:
        total = max(1, r["points"])
        top = sorted(r["labels"].items(), key=lambda kv: -kv[1])
        hist = " ".join(f"{k} {100 * v / total:.0f}" for k, v in top[:6])
        if len(top) > 6:
            hist += f" +{len(top) - 6}"
        table.add_row(
            r["sequence"], r["scenario"], str(r["frames"]), f"{r['points']:,}",
            f"{r['distance_m']:.0f}", hist, "kept" if r.get("kept") else f"{r['seconds']:.1f}",
        )  # fmt: skip
    console().print(table)
