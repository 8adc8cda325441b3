"""generate-world speed and memory. Results: benchmarks/README.md.

    .venv/bin/python benchmarks/bench_world.py speed [--frames 200] [--rounds 3] [--no-inline]
    .venv/bin/python benchmarks/bench_world.py memory [--short 200] [--long 2000]
    .venv/bin/python benchmarks/bench_world.py quickstart

speed: a town (seed 1) with a 64x1024 sensor. `generate` is the steady frame rate of
`generate_sequence` (traffic step, sweep, log write; world building excluded, timed apart);
`bare` is `RaycastingScene.cast_rays` alone, on the same static scene, with the same rays
(the sweep's rays, rebuilt from the logged poses). Rounds alternate between the two, so both
see the same machine load; the ratio is taken per round. On a shared machine the load moves
between the two halves of a round: from round 1 on, the bare casts also run just before the
sequence (on the previous round's log: the same sequence, byte for byte), and `ratio_bracketed`
divides by the mean of the two bare rates. `*_cpu_ms` are CPU seconds of the whole process a
frame (all threads: the casts' TBB workers, the log writer), which the load moves far less,
plus the casting process's. `generate` runs as the stage runs a sequence alone on this
machine: with a spare core, casting one sweep ahead in a second process (world/casting.py);
`inline` (unless --no-inline) is the same sequence cast in this process (the path where no
core is spare).

memory: peak RSS of a whole run at --short and at --long frames, each in a fresh process.

quickstart: wall time of `bevbuild generate-world` on the quickstart recipe (6 sequences,
2,200 frames of 32x1024, workers = 2).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _generate(
    frames: int, out: Path, channels=64, steps=1024, seed=1, cast_ahead: bool | None = None
) -> tuple[float, float, dict, float]:
    """(world build seconds, steady frames/s, summary, CPU ms a steady frame) of one town
    sequence. `cast_ahead` as `generate_sequence`'s (None: the default, a spare core decides).
    The CPU is this process's over the steady frames plus, with the cast ahead, the casting
    process's whole run (its own world build excluded: it has none) over the frames."""
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    stamps: dict[int, float] = {}
    cpu: dict[int, float] = {}

    def on_frame(n: int) -> None:
        stamps[n] = time.perf_counter()
        cpu[n] = time.process_time()

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    summary = generate_sequence(
        SequenceSpec(name="bench", scenario="town", seed=seed, frames=frames),
        SensorConfig(channels=channels, azimuth_steps=steps),
        out,
        on_frame=on_frame,
        cast_ahead=cast_ahead,
    )
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    child_cpu = (after.ru_utime - children.ru_utime) + (after.ru_stime - children.ru_stime)
    # the first frame carries the world build; the steady rate runs from frame 1 to the last
    build = stamps[1] - start
    fps = (frames - 1) / (stamps[frames] - stamps[1])
    cpu_ms = 1000 * ((cpu[frames] - cpu[1]) / (frames - 1) + child_cpu / frames)
    return build, fps, summary, cpu_ms


def _bare_rate(log_dir: Path) -> tuple[float, int, float]:
    """cast_rays frames/s on the sequence's static scene, with each sweep's own rays (and the
    scene's triangles, the casts' CPU ms a frame)."""
    from bevbuild.logs import LogReader
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world.lidar import Lidar, StaticScene
    from bevbuild.world.sequence import build_world

    log = LogReader(log_dir)
    gen = log.meta["generator"]
    sensor = SensorConfig(**gen["sensor"])
    spec = SequenceSpec(
        name=log.meta["sequence"], scenario=gen["scenario"], seed=gen["seed"], frames=gen["frames"]
    )
    _, _, mesh = build_world(spec, sensor)
    static = StaticScene(mesh)
    lidar = Lidar(sensor)
    poses = log.poses
    elapsed = cpu = 0.0
    n = len(poses) - 1
    for i in range(n):
        rays, _, _ = lidar.rays(poses[i], poses[i + 1])
        tensor = static.o3d.core.Tensor(rays)
        t0, c0 = time.perf_counter(), time.process_time()
        static.scene.cast_rays(tensor, nthreads=0)
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
    return n / elapsed, len(mesh), 1000 * cpu / n


def speed(frames: int, rounds: int, compare_inline: bool = True) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        previous = None
        for r in range(rounds):
            out = Path(tmp) / f"bench-{r}"
            before = _bare_rate(previous)[0] if previous is not None else None
            build, fps, summary, generate_cpu = _generate(frames, out)
            if compare_inline:  # the same sequence cast in this process
                inline = Path(tmp) / f"inline-{r}"
                _, inline_fps, _, inline_cpu = _generate(frames, inline, cast_ahead=False)
                shutil.rmtree(inline)
            bare, triangles, bare_cpu = _bare_rate(out)
            bracket = bare if before is None else (before + bare) / 2
            rows.append(
                {
                    "round": r,
                    "build_s": build,
                    "generate_fps": fps,
                    "bare_fps": bare,
                    "ratio": fps / bare,
                    "bare_fps_before": before if before is not None else bare,
                    "ratio_bracketed": fps / bracket,
                    "generate_cpu_ms": generate_cpu,
                    **(
                        {
                            "inline_fps": inline_fps,
                            "inline_ratio": inline_fps / bare,
                            "inline_cpu_ms": inline_cpu,
                        }
                        if compare_inline
                        else {}
                    ),
                    "bare_cpu_ms": bare_cpu,
                    "points_per_frame": summary["points"] / frames,
                    "triangles": triangles,
                    "load": os.getloadavg()[0],
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            if previous is not None:
                shutil.rmtree(previous)
            previous = out
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0] if k != "round"}
    return {"frames": frames, "rounds": rows, "median": med, "load": os.getloadavg()}


def _rss_child(frames: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        _generate(frames, Path(tmp) / "bench")
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


def memory(short: int, long: int) -> dict:
    out = {}
    for frames in (short, long):
        res = subprocess.run(
            [sys.executable, __file__, "_rss", str(frames)],
            capture_output=True,
            text=True,
            check=True,
        )
        out[frames] = float(res.stdout.strip().splitlines()[-1])
        print(f"{frames} frames: peak RSS {out[frames]:.0f} MiB", flush=True)
    return {"peak_rss_mib": out, "ratio": out[long] / out[short]}


def quickstart() -> dict:
    ws = Path(tempfile.mkdtemp(prefix="bench-world-"))
    try:
        t0 = time.perf_counter()
        subprocess.run(
            [str(Path(sys.executable).parent / "bevbuild"), "-w", str(ws), "generate-world", "-q"],
            check=True,
        )
        wall = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in (ws / "logs").rglob("*") if p.is_file())
    finally:
        shutil.rmtree(ws, ignore_errors=True)
    return {"wall_s": wall, "log_bytes": size, "load": os.getloadavg()}


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--frames", type=int, default=200)
    s.add_argument("--rounds", type=int, default=3)
    s.add_argument(
        "--no-inline", action="store_true", help="skip the same sequence cast in-process"
    )
    m = sub.add_parser("memory")
    m.add_argument("--short", type=int, default=200)
    m.add_argument("--long", type=int, default=2000)
    sub.add_parser("quickstart")
    r = sub.add_parser("_rss")
    r.add_argument("frames", type=int)
    a = p.parse_args()
    if a.what == "speed":
        print(json.dumps(speed(a.frames, a.rounds, not a.no_inline)["median"], indent=2))
    elif a.what == "memory":
        print(json.dumps(memory(a.short, a.long), indent=2))
    elif a.what == "quickstart":
        print(json.dumps(quickstart(), indent=2))
    else:
        _rss_child(a.frames)


if __name__ == "__main__":
    main()
