"""Speed and size of `bevbuild accumulate` on generated logs (results: benchmarks/README.md).

    .venv/bin/python benchmarks/bench_accumulate.py            # odometry, bev (+ size), memory
    .venv/bin/python benchmarks/bench_accumulate.py odometry   # one of them
    .venv/bin/python benchmarks/bench_accumulate.py paper      # the paper-scale run (long)

- odometry: KISS-ICP frames/s of the stage (streaming the log, semantic ground removal) and
  its ratio to a bare loop of `KissICP.register_frame` on the same points held in memory.
- bev: BEV samples/s at 256 x 256 (0.3125 m), 29 classes, counts mode, 2 workers, gt poses.
- size (with bev): bytes per sample on disk against dense float16 D = 384 maps (x and x*).
- memory: peak RSS of a whole accumulate (KISS-ICP, quickstart grid) at 200 and 2,000 frames.
- paper: ~7,000 augmented training and ~180 evaluation samples at 256 x 256 from generated
  logs, generate-world included, 2 workers; wall time, peak RSS, disk.

Logs are generated once into --work (default /tmp/bevbuild-bench-accumulate) and reused.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def town_log(work: Path, name: str, seed: int, frames: int, channels: int, azimuth: int) -> Path:
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    path = work / "logs" / name
    if not (path / "meta.json").is_file():
        spec = SequenceSpec(name=name, scenario="town", seed=seed, frames=frames)
        generate_sequence(spec, SensorConfig(channels=channels, azimuth_steps=azimuth), path)
    return path


def bench_odometry(work: Path) -> dict:
    from kiss_icp.kiss_icp import KissICP

    from bevbuild.accumulate.ground_removal import registration_mask
    from bevbuild.accumulate.odometry import (
        estimate_poses,
        kiss_icp_config,
        relative_to_first,
        trajectory_errors,
    )
    from bevbuild.logs import LogReader
    from bevbuild.taxonomy import Taxonomy

    path = town_log(work, "odo-town", 1, 300, 32, 1024)
    tax = Taxonomy.load("carla")
    select = registration_mask(tax, tax.index_of(np.arange(int(tax.ids.max()) + 2)))
    reader = LogReader(path)
    t0 = time.perf_counter()
    est = estimate_poses(LogReader(path), "kiss-icp", 80.0, 1.8, select=select)
    stage = time.perf_counter() - t0
    frames = [reader[i] for i in range(len(reader))]
    inputs = []
    for f in frames:
        keep = select(f)
        inputs.append(
            (
                np.ascontiguousarray(f.xyz[keep], np.float64),
                np.ascontiguousarray(f.t[keep], np.float64),
            )
        )
    icp = KissICP(kiss_icp_config(80.0))
    t0 = time.perf_counter()
    for xyz, t in inputs:
        icp.register_frame(xyz, t)
    bare = time.perf_counter() - t0
    errors = trajectory_errors(relative_to_first(reader.poses), est)
    return {
        "frames": len(frames),
        "points_per_frame": float(np.mean([len(f) for f in frames])),
        "registered_per_frame": float(np.mean([len(x) for x, _ in inputs])),
        "stage_frames_per_s": len(frames) / stage,
        "bare_frames_per_s": len(frames) / bare,
        "ratio": bare / stage,
        **errors,
    }


def _recipe(splits: dict, **accumulate) -> dict:
    acc = {
        "poses": "gt",
        "grid_size": 256,
        "resolution_m": 0.3125,
        "past_horizon_m": 20.0,
        "future_horizon_m": 40.0,
        "spacing_m": 5.0,
        "workers": 2,
        "augment": {"copies": 4},
    }
    acc.update(accumulate)
    return {"name": "bench", "seed": 0, "taxonomy": "carla", "splits": splits, "accumulate": acc}


def bench_bev(work: Path) -> dict:
    from bevbuild.accumulate import accumulate
    from bevbuild.recipe import parse_recipe
    from bevbuild.workspace import Workspace

    for k in (1, 2):
        town_log(work, f"bev-town-{k}", k, 250, 32, 1024)
    recipe = parse_recipe(_recipe({"train": ["bev-town-1", "bev-town-2"]}), "bench")
    load = os.getloadavg()[0]
    result = accumulate(Workspace(work), recipe, progress=False)
    n = result["splits"]["train"]["samples"]
    seconds = result["phase_seconds"]["accumulate"]
    nbytes = result["splits"]["train"]["bytes"]
    dense = 256 * 256 * 384 * 2 * 2  # x and x*, float16, D = 384
    cpu = sum(s["cpu_seconds"] for s in result["sequences"].values())
    return {
        "samples": n,
        "accumulate_seconds": seconds,
        "samples_per_s": n / seconds,
        "cpu_seconds": cpu,
        "samples_per_cpu_s": n / cpu,
        "load_before": load,
        "bytes_per_sample": nbytes / n,
        "dense_bytes_per_sample": dense,
        "smaller_by": dense / (nbytes / n),
        "peak_map_entries": max(s["peak_map_entries"] for s in result["sequences"].values()),
    }


_CHILD = """
import json, resource, sys
sys.path.insert(0, {root!r})
from bevbuild.accumulate import accumulate
from bevbuild.recipe import parse_recipe
from bevbuild.workspace import Workspace
r = accumulate(Workspace({ws!r}), parse_recipe(json.loads({recipe!r}), "bench"), progress=False)
print(json.dumps({{"rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "samples": r["splits"]["train"]["samples"], "seconds": r["seconds"]}}))
"""


def bench_memory(work: Path) -> dict:
    out = {}
    for frames in (200, 2000):
        name = f"mem-town-{frames}"
        town_log(work, name, 7, frames, 32, 512)
        recipe = _recipe(
            {"train": [name]},
            poses="kiss-icp",
            grid_size=128,
            resolution_m=0.5,
            past_horizon_m=15.0,
            future_horizon_m=30.0,
            spacing_m=4.0,
            workers=1,
        )
        code = _CHILD.format(root=str(ROOT), ws=str(work), recipe=json.dumps(recipe))
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(done.stderr)
        out[frames] = json.loads(done.stdout.strip().splitlines()[-1])
    out["ratio"] = out[2000]["rss_mb"] / out[200]["rss_mb"]
    return out


PAPER_WORLD = [  # (name, scenario, seed, frames): ~7,000 training, ~180 evaluation samples
    ("train-town-a", "town", 1, 2100),
    ("train-town-b", "town", 4, 2100),
    ("train-highway", "highway", 2, 2100),
    ("test-urban", "town", 101, 700),
    ("test-highway", "highway", 102, 200),
]


def bench_paper(work: Path) -> dict:
    """generate-world + accumulate of a paper-scale recipe, each stage in a subprocess."""
    ws = work / "paper-ws"
    recipe = {
        "name": "paper-bench",
        "seed": 0,
        "taxonomy": "carla",
        "splits": {
            "train": [n for n, *_ in PAPER_WORLD if n.startswith("train")],
            "urban": ["test-urban"],
            "highway": ["test-highway"],
        },
        "world": {
            "workers": 2,
            "sensor": {"channels": 64, "azimuth_steps": 1024},
            "sequences": [
                {"name": n, "scenario": s, "seed": seed, "frames": f}
                for n, s, seed, f in PAPER_WORLD
            ],
        },
        "accumulate": _recipe({}, poses="open3d")["accumulate"],
    }
    import tomli_w

    shutil.rmtree(ws, ignore_errors=True)  # a rerun would keep complete logs: time afresh
    ws.mkdir(parents=True)
    path = work / "paper.toml"
    path.write_text(tomli_w.dumps(recipe))
    bevbuild = [sys.executable, "-m", "bevbuild.cli", "-w", str(ws), "-p", str(path)]
    times = {}
    for stage in ("generate-world", "accumulate"):
        t0 = time.perf_counter()
        done = subprocess.run([*bevbuild, stage], cwd=ROOT, capture_output=True, text=True)
        times[stage] = time.perf_counter() - t0
        if done.returncode:
            raise RuntimeError(done.stderr[-2000:])
        print(done.stdout[-3000:], flush=True)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)

    def size(p: Path) -> int:
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())

    from bevbuild.dataset import open_dataset

    samples = {s: len(open_dataset(ws / "bev" / f"{s}.zarr")) for s in recipe["splits"]}
    return {
        "seconds": times,
        "minutes_total": sum(times.values()) / 60,
        "peak_rss_mb_largest_process": usage.ru_maxrss / 1024,
        "samples": samples,
        "logs_gb": size(ws / "logs") / 1e9,
        "datasets_gb": size(ws / "bev") / 1e9,
        "odometry": json.loads((ws / "bev" / "odometry.json").read_text()),
    }


BENCHES = {
    "odometry": bench_odometry,
    "bev": bench_bev,
    "memory": bench_memory,
    "paper": bench_paper,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="*", default=["odometry", "bev", "memory"])
    parser.add_argument("--work", type=Path, default=Path("/tmp/bevbuild-bench-accumulate"))
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"cpus: {os.cpu_count()}, load: {os.getloadavg()}", flush=True)
    results = {}
    for name in args.which:
        t0 = time.perf_counter()
        results[name] = BENCHES[name](args.work)
        print(f"{name} ({time.perf_counter() - t0:.0f} s):", json.dumps(results[name], indent=1))
        print(f"load: {os.getloadavg()}", flush=True)
    (args.work / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
