"""`generate_world`, the stage: the recipe's sequences of the procedural world, as bevbuild-log/1
logs in WORKSPACE/logs/, one job per sequence.

Which sequences (sequences.py) -> keep the logs already complete (kept_logs.py) -> generate
the others (`generate_sequence`, sequence.py), each a job run by the executor, with a progress
bar per sequence -> the closing table (summary.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import BevbuildError
from ..recipe import Recipe, SensorConfig, SequenceSpec
from .kept_logs import check_writable, complete_log
from .sequence import generate_sequence
from .sequences import resolve_sequences
from .summary import print_summary

__all__ = [
    "SequenceJob",
    "generate_sequence",
    "generate_world",
    "run_sequence",
]


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to generate, wherever it runs: its spec, the sensor and the log folder
    (absolute: a Ray worker does not run in this directory)."""

    spec: SequenceSpec
    sensor: SensorConfig
    path: Path
    cast_ahead: bool | None = None  # None: where the process has a spare core (casting.py)


def run_sequence(job: SequenceJob, report: Callable[[int], None] | None) -> dict:
    """One job: `generate_sequence`, reporting frames done every 10 frames and at the end."""
    if report is None:
        return generate_sequence(job.spec, job.sensor, job.path, cast_ahead=job.cast_ahead)

    def on_frame(done: int) -> None:
        if done % 10 == 0 or done == job.spec.frames:
            report(done)

    return generate_sequence(
        job.spec, job.sensor, job.path, on_frame=on_frame, cast_ahead=job.cast_ahead
    )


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
    dict per sequence, in the order given. One job per sequence, run by `executor`
    (default the recipe's: local, `workers` processes; or ray). A sequence whose log is
    already complete and current (`complete_log`) is kept (summary `kept`), unless `force`,
    so a rerun after an interruption generates only what is missing."""
    from ..atomic import clean_stale
    from ..executor import resolve_settings, session

    cfg = recipe.world
    specs = resolve_sequences(recipe, sequences)
    workers, executor, ray_address = resolve_settings(cfg, workers, executor, ray_address)
    sensor = cfg.sensor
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
    """Generate the sequences `todo` (indices into specs) by `run_jobs(**run)`, filling in
    their `results` as they complete; a bar per sequence, moved every 5 frames and at the end."""
    from ..executor import run_jobs
    from ..progress import bar
    from .casting import spare_cores

    with bar(progress) as frames_bar:
        tasks = [frames_bar.add_task(f"{s.name} ({s.scenario})", total=s.frames) for s in specs]

        def show(i: int, done: int) -> None:
            if done % 5 == 0 or done == specs[i].frames:
                frames_bar.update(tasks[i], completed=done)

        for i, r in enumerate(results):
            if r is not None:
                show(i, specs[i].frames)
        # a sequence casts one sweep ahead in a second process only where cores are left over
        # once every sequence running at once has one (on 2 cores: a sequence alone); Ray
        # tasks share their node's cores as a local pool does, and cast in-process
        concurrent = max(1, min(run["workers"], len(todo)))
        ahead = run["executor"] == "local" and spare_cores() >= 2 * concurrent
        jobs = [
            SequenceJob(specs[i], sensor, ws.log(specs[i].name).absolute(), ahead) for i in todo
        ]
        names = [f"sequence {specs[i].name!r}" for i in todo]
        on_progress = (lambda k, done: show(todo[k], done)) if progress else None
        done_jobs = run_jobs(
            run_sequence,
            jobs,
            names=names,
            on_progress=on_progress,
            single_thread_blas=False,
            **run,
        )
        for k, summary in done_jobs:
            results[todo[k]] = summary
            show(todo[k], specs[todo[k]].frames)
