"""One sequence of the procedural world (`generate_sequence`), as a bevbuild-log/1 log.

Road layout (roads.py) -> static labelled mesh (`build_static_world`) -> traffic stepped at
the sensor rate (traffic.py) -> one LiDAR sweep per step (lidar.py) -> LogWriter, frame by
frame (in a second thread, `BackgroundWriter`), so memory does not grow with the number of
frames. A top-down PNG goes beside the log (figure.py). Everything depends only on the
sequence spec and the sensor: same seed, same bytes.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..recipe import SensorConfig, SequenceSpec

if TYPE_CHECKING:
    from .ground import Ground
    from .layout import RoadLayout
    from .lidar import Lidar, Sweep
    from .mesh import Mesh

WORLD_VERSION = 4  # bump when the same spec would give other bytes
FIGURE_NAME = "topdown.png"
N_LABELS = 256  # label counts are kept for ids 0..255 (and at least the taxonomy's)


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


def build_world(spec: SequenceSpec, sensor: SensorConfig) -> tuple[RoadLayout, Ground, Mesh]:
    """The road layout (with the ego's route for the sequence's duration), the ground and the
    static labelled mesh of a sequence: the world its sweeps see."""
    from .ground import Ground
    from .roads import build_layout

    duration = spec.frames / sensor.rate_hz
    layout = build_layout(spec.scenario, spec.seed, duration, sensor.max_range_m + 40.0)
    ground = Ground(spec.seed)
    return layout, ground, build_static_world(layout, ground, spec.seed)


def build_static_world(layout: RoadLayout, ground: Ground, seed: int) -> Mesh:
    """The labelled static mesh of a layout (deterministic for a seed): roads and markings
    first (surfaces.py), then the dressing of the layout's style, a town (town_dressing.py),
    a highway (highway_dressing.py) or open land (verges.py). Objects (furniture.py) are
    placed along the road edges the layout names, and never on a road: the builder's
    occupancy raster of the roads and of everything placed so far is checked before each
    one. Terrain comes last, where the sensor can see it."""
    from .builder import WorldBuilder
    from .highway_dressing import dress_highway
    from .surfaces import markings, road_surfaces, terrain
    from .town_dressing import dress_town
    from .verges import dress_open_land, verge_edges

    wb = WorldBuilder(layout, ground, seed)
    road_surfaces(wb)
    markings(wb)
    if not layout.edges and layout.style != "town":
        layout.edges = verge_edges(wb)
    wb.road_grid = wb.occ.grid.copy()  # the roads alone, before any object
    if layout.style == "town":
        dress_town(wb)
    elif layout.style == "highway":
        dress_highway(wb)
    else:
        dress_open_land(wb)
    terrain(wb)
    return wb.mb.build()


@dataclass
class _World:
    """What a sequence's sweeps are made from: the layout, the static mesh and the LiDAR."""

    layout: RoadLayout
    ground: Ground
    mesh: Mesh
    lidar: Lidar

    @classmethod
    def build(cls, spec: SequenceSpec, sensor: SensorConfig) -> _World:
        from .lidar import Lidar

        layout, ground, mesh = build_world(spec, sensor)
        return cls(layout, ground, mesh, Lidar(sensor))


def _sweeps(
    spec: SequenceSpec, sensor: SensorConfig, world: _World, ahead: bool
) -> Iterator[tuple[int, np.ndarray, Sweep]]:
    """(frame, pose, sweep) of every frame, in order; each sweep's own randomness is seeded
    by its frame number."""
    from .casting import caster
    from .traffic import Traffic

    lidar, mesh = world.lidar, world.mesh
    frames = spec.frames
    traffic = Traffic(world.layout, world.ground, spec.seed, sensor.rate_hz, sensor.max_range_m)
    with caster(mesh, lidar.n_rays, ahead and frames > 1) as cast:
        last_end, pose1 = None, None

        def submit(f: int):
            """Step the traffic to sweep f, make its rays and hand them to the caster."""
            nonlocal last_end, pose1
            start, end = traffic.step()
            # a sweep starts where the last one ended: that pose is computed once
            if start["ego"] != last_end:
                pose1 = traffic.sensor_pose(start, sensor.mount_height_m)
            pose0, last_end = pose1, end["ego"]
            pose1 = traffic.sensor_pose(end, sensor.mount_height_m)
            rays = lidar.rays(pose0, pose1, out=cast.rays_buffer(f))
            cast.submit(f)
            return pose0, rays, traffic.objects_between(start, end)

        # sweep f + 1 is cast (with CastAhead, in the other process) while f is finished here
        pending = submit(0)
        for f in range(frames):
            pose0, rays, objects = pending
            if f + 1 < frames:
                pending = submit(f + 1)
            t_hit, prim = cast.result(f)
            rng = np.random.default_rng([spec.seed, 0x5EED, f])
            yield f, pose0, lidar.finish(mesh, pose0, rays, t_hit, prim, objects, rng)


class BackgroundWriter:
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

    def __enter__(self) -> BackgroundWriter:
        self.thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.queue.put(None)
        self.thread.join()
        if exc_type is None and self.error is not None:
            raise self.error


def _cast_ahead(cast_ahead: bool | None) -> bool:
    from .casting import spare_cores

    return spare_cores() >= 2 if cast_ahead is None else cast_ahead


def generate_sequence(
    spec: SequenceSpec,
    sensor: SensorConfig,
    path: str | Path,
    *,
    on_frame: Callable[[int], None] | None = None,
    cast_ahead: bool | None = None,
) -> dict:
    """Generate one sequence into `path` (written to a temporary folder, renamed when done).

    `cast_ahead`: cast each sweep in a second process one sweep ahead (casting.py); the default
    does where this process has a spare core. The log is the same either way. `on_frame(n)`:
    n frames are done.

    The world is labelled with CARLA's tags, whatever taxonomy a recipe names: the log says
    `taxonomy = "carla"`, and the later stages map from there."""
    from ..logs import LogWriter
    from ..taxonomy import Taxonomy
    from .figure import write_topdown

    started = time.perf_counter()
    path = Path(path)
    tax = Taxonomy.load("carla")
    world = _World.build(spec, sensor)
    layout, mesh = world.layout, world.mesh

    counts = np.zeros(max(len(tax.classes), N_LABELS), np.int64)
    path_xy = np.zeros((spec.frames, 2))
    n_points = 0
    info = {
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
        extra={"world": info},
    ) as writer:
        sweeps = _sweeps(spec, sensor, world, _cast_ahead(cast_ahead))
        with BackgroundWriter(writer) as background, contextlib.closing(sweeps):
            for f, pose0, sweep in sweeps:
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
