"""`generate_world`: the recipe's sequences of the procedural world, as bevbuild-log/1 logs.

One sequence: road layout (roads.py) -> static labelled mesh (scene.py) -> traffic stepped at
the sensor rate (traffic.py) -> one LiDAR sweep per step (lidar.py) -> LogWriter, frame by
frame, so memory does not grow with the number of frames. A top-down PNG goes beside the log.
Everything depends only on the sequence spec and the sensor: same seed, same bytes.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from ..recipe import Recipe, SensorConfig, SequenceSpec

WORLD_VERSION = 2  # bump when the same spec would give other bytes
FIGURE_NAME = "topdown.png"


def default_sequences(recipe: Recipe) -> list[SequenceSpec]:
    return list(recipe.world.sequences) or [SequenceSpec(name="town-000", seed=recipe.seed)]


def generator_config(spec: SequenceSpec, sensor: SensorConfig) -> dict:
    """Everything that determines a sequence: written into meta.json["generator"]."""
    return {
        "name": "bevbuild.world",
        "version": WORLD_VERSION,
        "scenario": spec.scenario,
        "seed": spec.seed,
        "frames": spec.frames,
        "sensor": sensor.model_dump(mode="json"),
    }


def generate_sequence(
    spec: SequenceSpec,
    sensor: SensorConfig,
    path: str | Path,
    *,
    on_frame: Callable[[int], None] | None = None,
) -> dict:
    """Generate one sequence into `path` (written to a temporary folder, renamed when done).

    The world is labelled with CARLA's tags, whatever taxonomy a recipe names: the log says
    `taxonomy = "carla"`, and the later stages map from there."""
    from ..logs import LogWriter
    from ..taxonomy import Taxonomy
    from .figure import write_topdown
    from .ground import Ground
    from .lidar import Lidar, StaticScene
    from .roads import build_layout
    from .scene import build_static_world
    from .traffic import Traffic

    started = time.perf_counter()
    path = Path(path)
    tax = Taxonomy.load("carla")
    duration = spec.frames / sensor.rate_hz
    layout = build_layout(spec.scenario, spec.seed, duration, sensor.max_range_m + 40.0)
    ground = Ground(spec.seed)
    mesh = build_static_world(layout, ground, spec.seed)
    static = StaticScene(mesh)
    lidar = Lidar(sensor)
    traffic = Traffic(layout, ground, spec.seed, sensor.rate_hz, sensor.max_range_m)

    counts = np.zeros(max(len(tax.classes), 256), np.int64)
    path_xy = np.zeros((spec.frames, 2))
    n_points = 0
    world = {
        "extent_m": [round(float(v), 3) for v in layout.extent],
        "static_triangles": len(mesh),
        "lanes": len(layout.lanes()),
    }
    with LogWriter(
        path,
        sequence=spec.name,
        source="procedural",
        taxonomy="carla",
        sensor={**sensor.model_dump(mode="json"), "model": "spinning, clockwise from behind"},
        seed=spec.seed,
        generator=generator_config(spec, sensor),
        extra={"world": world},
    ) as writer:
        with _WriterThread(writer) as background:
            for f in range(spec.frames):
                start, end = traffic.step()
                pose0 = traffic.sensor_pose(start, sensor.mount_height_m)
                pose1 = traffic.sensor_pose(end, sensor.mount_height_m)
                rng = np.random.default_rng([spec.seed, 0x5EED, f])
                sweep = lidar.scan(static, pose0, pose1, traffic.objects_between(start, end), rng)
                background.write_frame(
                    f, f / sensor.rate_hz, pose0, sweep.xyz, sweep.t, sweep.instance, sweep.label
                )
                counts += np.bincount(sweep.label, minlength=len(counts))[: len(counts)]
                n_points += len(sweep.xyz)
                path_xy[f] = pose0[:2, 3]
                if on_frame is not None:
                    on_frame(f + 1)
        steps = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
        names = [c.name for c in tax.classes]
        labels = {names[i]: int(counts[i]) for i in np.flatnonzero(counts) if i < len(names)}
        # meta.json is written when the writer closes: the world's totals go in now
        writer.meta["world"].update(distance_m=round(float(steps.sum()), 3), label_points=labels)
    write_topdown(
        path / FIGURE_NAME,
        mesh,
        layout.extent,
        path_xy,
        tax.colors,
        names,
        f"{spec.name}: {spec.scenario}, seed {spec.seed}, {spec.frames} frames",
    )
    return {
        "sequence": spec.name,
        "scenario": spec.scenario,
        "seed": spec.seed,
        "frames": spec.frames,
        "points": n_points,
        "distance_m": writer.meta["world"]["distance_m"],
        "labels": labels,
        "seconds": time.perf_counter() - started,
        "path": str(path),
    }


class _WriterThread:
    """Hands frames to the LogWriter in a second thread, at most one frame ahead, so the
    parquet compression (which releases the GIL) overlaps the next sweep. Frames stay in
    order; an error in the writer comes back on the next frame or at the end."""

    def __init__(self, writer):
        self.writer = writer
        self.queue: queue.Queue = queue.Queue(maxsize=1)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="log-writer", daemon=True)

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            if self.error is None:
                try:
                    frame, ts, pose, xyz, t, instance, label = item
                    self.writer.write_frame(frame, ts, pose, xyz, t, instance, label=label)
                except BaseException as exc:  # re-raised in the main thread
                    self.error = exc

    def write_frame(self, *item) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(item)

    def __enter__(self) -> _WriterThread:
        self.thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.queue.put(None)
        self.thread.join()
        if exc_type is None and self.error is not None:
            raise self.error


def _unit(args) -> dict:
    """One sequence wherever it runs; frame progress goes to `reports` when there is one."""
    spec, sensor, path, reports, index = args
    if reports is None:
        return generate_sequence(spec, sensor, path)

    def report(done: int) -> None:
        if done % 10 == 0 or done == spec.frames:
            reports.put((index, done))

    return generate_sequence(spec, sensor, path, on_frame=report)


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


def _check_writable(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BevbuildError(f"cannot write here: {exc.strerror or exc}", directory) from None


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
    dict per sequence, in the order given. One unit of work per sequence, run by `executor`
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
        _check_writable(ws.logs)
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
    """Generate the sequences `todo` (indices into specs) by `run_units(**run)`, filling in
    their `results` as they complete."""
    from ..executor import progress_channel, run_units

    bar = _Progress(specs, progress)
    with bar:
        for i, r in enumerate(results):
            if r is not None:
                bar.update(i, specs[i].frames)
        callback = bar.update if bar.enabled else None
        with progress_channel(
            callback, executor=run["executor"], workers=run["workers"], units=len(todo)
        ) as reports:
            # absolute paths: a Ray worker does not run in this directory
            units = [(specs[i], sensor, ws.log(specs[i].name).absolute(), reports, i) for i in todo]
            names = [f"sequence {specs[i].name!r}" for i in todo]
            for k, summary in run_units(_unit, units, names=names, **run):
                results[todo[k]] = summary
                bar.update(todo[k], specs[todo[k]].frames)


class _Progress:
    """A rich progress bar per sequence (or nothing), updated with frames done."""

    def __init__(self, specs: list[SequenceSpec], enabled: bool):
        self.specs = specs
        self.enabled = enabled
        self.bar = None
        self.tasks: list = []

    def __enter__(self):
        if self.enabled:
            from ..progress import progress

            self.bar = progress()
            self.bar.__enter__()
            self.tasks = [
                self.bar.add_task(f"{s.name} ({s.scenario})", total=s.frames) for s in self.specs
            ]
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def update(self, i: int, done: int) -> None:
        if self.bar is not None and (done % 5 == 0 or done == self.specs[i].frames):
            self.bar.update(self.tasks[i], completed=done)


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
