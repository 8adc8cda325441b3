"""One sequence of the procedural world (`generate_sequence`), as a bevbuild-log/1 log.

Road layout (roads.py) -> static labelled mesh (scene.py) -> traffic stepped at the sensor
rate (traffic.py) -> one LiDAR sweep per step (lidar.py) -> LogWriter, frame by frame (in a
second thread, background_writer.py), so memory does not grow with the number of frames. A
top-down PNG goes beside the log (figure.py). Everything depends only on the sequence spec and
the sensor: same seed, same bytes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..recipe import SensorConfig, SequenceSpec

if TYPE_CHECKING:
    from .ground import Ground
    from .layout import RoadLayout
    from .mesh import Mesh

WORLD_VERSION = 4  # bump when the same spec would give other bytes
FIGURE_NAME = "topdown.png"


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
    from .scene import build_static_world

    duration = spec.frames / sensor.rate_hz
    layout = build_layout(spec.scenario, spec.seed, duration, sensor.max_range_m + 40.0)
    ground = Ground(spec.seed)
    return layout, ground, build_static_world(layout, ground, spec.seed)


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
    does where this process has a spare core. The log is the same either way.

    The world is labelled with CARLA's tags, whatever taxonomy a recipe names: the log says
    `taxonomy = "carla"`, and the later stages map from there."""
    from ..logs import LogWriter
    from ..taxonomy import Taxonomy
    from .background_writer import BackgroundWriter
    from .casting import caster, spare_cores
    from .figure import write_topdown
    from .lidar import Lidar
    from .traffic import Traffic

    started = time.perf_counter()
    path = Path(path)
    tax = Taxonomy.load("carla")
    layout, ground, mesh = build_world(spec, sensor)
    lidar = Lidar(sensor)
    if cast_ahead is None:
        cast_ahead = spare_cores() >= 2
    ahead = cast_ahead and spec.frames > 1
    traffic = Traffic(layout, ground, spec.seed, sensor.rate_hz, sensor.max_range_m)

    counts = np.zeros(max(len(tax.classes), 256), np.int64)
    path_xy = np.zeros((spec.frames, 2))
    n_points = 0
    world = {
        "extent_m": [round(float(v), 3) for v in layout.extent],
        "static_triangles": len(mesh),
        "lanes": len(layout.lanes()),
    }
    with (
        LogWriter(
            path,
            sequence=spec.name,
            source="procedural",
            taxonomy="carla",
            sensor={**sensor.model_dump(mode="json"), "model": "spinning, clockwise from behind"},
            seed=spec.seed,
            generator=generator_config(spec, sensor),
            extra={"world": world},
        ) as writer,
        caster(mesh, lidar.n_rays, ahead) as cast,
        BackgroundWriter(writer) as background,
    ):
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
        for f in range(spec.frames):
            pose0, rays, objects = pending
            if f + 1 < spec.frames:
                pending = submit(f + 1)
            t_hit, prim = cast.result(f)
            rng = np.random.default_rng([spec.seed, 0x5EED, f])
            sweep = lidar.finish(mesh, pose0, rays, t_hit, prim, objects, rng)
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
