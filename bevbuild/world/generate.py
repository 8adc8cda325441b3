"""`generate_world`, the stage: the recipe's sequences of the procedural world, as bevbuild-log/1
logs in WORKSPACE/logs/, one job per sequence.

Which sequences (`resolve_sequences`) -> keep the logs already complete (`complete_log`) ->
generate the others (`generate_sequence`, sequence.py), each a `SequenceJob` run by
`executor.run_jobs`, with a progress bar per sequence -> the closing table (`print_summary`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import BevbuildError
from ..recipe import Recipe, SensorConfig, SequenceSpec
from .sequence import FIGURE_NAME, generate_sequence, generator_config

if TYPE_CHECKING:
    from ..workspace import Workspace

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


@dataclass(frozen=True)
class _Run:
    """What one `generate_world` call generates, and how: the sequences, the sensor, where
    the logs go, the executor's settings and whether bars are shown."""

    ws: Workspace
    specs: tuple[SequenceSpec, ...]
    sensor: SensorConfig
    executor: str
    workers: int
    ray_address: str | None
    progress: bool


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
    from .memory import check_bounds, check_fits

    cfg = recipe.world
    specs = resolve_sequences(recipe, sequences)
    workers, executor, ray_address = resolve_settings(cfg, workers, executor, ray_address)
    sensor = cfg.sensor
    check_bounds(sensor, specs, recipe.source)
    if executor == "local":  # (Ray's jobs run in its nodes' memory)
        check_fits(sensor, specs, workers, recipe.source)  # before anything is written
    run = _Run(ws, tuple(specs), sensor, executor, workers, ray_address, progress)
    with session(executor, workers, ray_address):  # Ray reached before anything is written
        check_writable(ws.logs)
        clean_stale(ws.logs)
        results: list[dict | None] = [None] * len(specs)
        if not force:
            for i, spec in enumerate(specs):
                results[i] = complete_log(ws.log(spec.name), spec, sensor)
        try:
            _generate(run, results)
        except OSError as exc:
            raise BevbuildError(f"cannot write the logs: {exc}", ws.logs) from None
        finally:
            clean_stale(ws.logs)
    recipe.write_resolved(ws.logs)
    if progress:
        print_summary(results)
    return results  # type: ignore[return-value]


def _generate(run: _Run, results: list[dict | None]) -> None:
    """Generate the sequences whose `results` are None by `executor.run_jobs`, filling them
    in as they complete: in the order given where they run one after the other, the longest
    first on a pool or Ray (so that no long sequence starts last). A bar per sequence, moved
    every 5 frames and at the end."""
    from ..executor import in_process, run_jobs
    from ..progress import bar
    from .casting import spare_cores

    specs = run.specs
    todo = [i for i, r in enumerate(results) if r is None]
    if not in_process(run.executor, run.workers, len(todo)):
        todo.sort(key=lambda i: -specs[i].frames)
    # a sequence casts one sweep ahead in a second process only where cores are left over
    # once every sequence running at once has one (on 2 cores: a sequence alone); Ray
    # tasks share their node's cores as a local pool does, and cast in-process
    concurrent = max(1, min(run.workers, len(todo)))
    ahead = run.executor == "local" and spare_cores() >= 2 * concurrent
    with bar(run.progress) as frames_bar:
        tasks = [frames_bar.add_task(f"{s.name} ({s.scenario})", total=s.frames) for s in specs]

        def show(i: int, done: int) -> None:
            if done % 5 == 0 or done == specs[i].frames:
                frames_bar.update(tasks[i], completed=done)

        for i, r in enumerate(results):
            if r is not None:
                show(i, specs[i].frames)
        jobs = [
            SequenceJob(specs[i], run.sensor, run.ws.log(specs[i].name).absolute(), ahead)
            for i in todo
        ]
        done_jobs = run_jobs(
            run_sequence,
            jobs,
            names=[f"sequence {specs[i].name!r}" for i in todo],
            executor=run.executor,
            workers=run.workers,
            ray_address=run.ray_address,
            on_progress=(lambda k, done: show(todo[k], done)) if run.progress else None,
            single_thread_blas=False,
        )
        for k, summary in done_jobs:
            results[todo[k]] = summary
            show(todo[k], specs[todo[k]].frames)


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
