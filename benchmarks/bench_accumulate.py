"""Speed and size of `bevbuild accumulate` on generated logs (results: benchmarks/README.md).

    .venv/bin/python benchmarks/bench_accumulate.py            # all but paper
    .venv/bin/python benchmarks/bench_accumulate.py odometry   # one of them
    .venv/bin/python benchmarks/bench_accumulate.py paper      # the paper-scale run (long)

- odometry: KISS-ICP frames/s of the stage (streaming the log, semantic ground removal) and
  its ratio to a bare loop of `KissICP.register_frame` on the same points held in memory
  (alternating rounds, wall and CPU); the whole odometry task (label histogram too) once.
- bev: BEV samples/s at 256 x 256 (0.3125 m), 29 classes, counts mode, 2 workers, gt poses.
- binning: the BEV stage (a sample's x and x* of every copy) against a bare np.bincount of
  the same entries into the same cells, in the same run; the accumulation phase's parts.
- size (with bev): bytes per sample on disk against dense float16 D = 384 maps (x and x*).
- memory: peak RSS of a whole accumulate (KISS-ICP, quickstart grid) at 200 and 2,000 frames.
- paper: ~7,000 augmented training and ~180 evaluation samples at 256 x 256 from generated
  logs, generate-world included, 2 workers, KISS-ICP poses (as pipelines/paper.toml); wall
  time, peak RSS, disk.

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


def bench_odometry(work: Path, rounds: int = 2) -> dict:
    """The stage's odometry (`estimate_poses` streaming the log: reading, the registration
    mask, KISS-ICP) against a bare `KissICP.register_frame` loop on the same points held in
    memory, interleaved sweep by sweep (the bare loop registers sweep i in the stage's
    `on_frame` of sweep i, its time taken out of the stage's), so both see the same load;
    wall and CPU time; also without the stage's first-motion search (once a sequence, for
    the second sweep: the ratio of the sweeps after it). The whole `odometry_task` (the label
    histogram and the dynamic filter's fit too) once, alone."""
    from kiss_icp.kiss_icp import KissICP

    import bevbuild.accumulate.odometry as initial_motion
    from bevbuild.accumulate.ground_removal import registration_mask
    from bevbuild.accumulate.inputs import SweepReader  # the stage's reader
    from bevbuild.accumulate.odometry import (
        OdometryJob,
        estimate_poses,
        kiss_icp_config,
        relative_to_first,
        trajectory_errors,
    )
    from bevbuild.accumulate.work import odometry_task
    from bevbuild.logs import LogReader
    from bevbuild.taxonomy import Taxonomy

    path = town_log(work, "odo-town", 1, 300, 32, 1024)
    tax = Taxonomy.load("carla")
    lookup = tax.label_lookup()
    reader = LogReader(path)
    select = registration_mask(tax, lookup)  # a fresh one: it counts sweeps (ground from the 11th)
    # the points only, as the stage: KISS-ICP does not use their times without deskewing (and
    # pybind's copy of them cost the bare loop 0.6 ms a sweep of 16,000 points)
    inputs = []
    for i in range(len(reader)):
        f = reader[i]
        inputs.append(np.ascontiguousarray(f.xyz[select(f)], np.float64))
    no_times = np.zeros(0)
    out: dict = {"frames": len(reader), "rounds": []}
    first_motion = initial_motion.first_motion
    search = [0.0]

    def timed_first_motion(*args):
        t0 = time.perf_counter()
        try:
            return first_motion(*args)
        finally:
            search[0] += time.perf_counter() - t0

    for _ in range(rounds):
        icp = KissICP(kiss_icp_config(80.0))
        bare = [0.0, 0.0]
        search[0] = 0.0
        pending = iter(inputs)

        def register_bare(frame) -> None:
            xyz = next(pending)  # noqa: B023 (this round's)
            t0, c0 = time.perf_counter(), time.process_time()
            icp.register_frame(xyz, no_times)  # noqa: B023
            bare[0] += time.perf_counter() - t0  # noqa: B023
            bare[1] += time.process_time() - c0  # noqa: B023

        load = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        initial_motion.first_motion = timed_first_motion  # (KissOdometry looks it up at its call)
        try:
            est = estimate_poses(
                SweepReader(path, times=False),  # as odometry_task reads a log it does not deskew
                "kiss-icp",
                80.0,
                1.8,
                select=registration_mask(tax, lookup),
                on_frame=register_bare,
            )
        finally:
            initial_motion.first_motion = first_motion
        stage = (time.perf_counter() - t0 - bare[0], time.process_time() - c0 - bare[1])
        out["rounds"].append(
            {
                # 0 when the stage registers as the bare loop does (a first-motion search
                # for the second sweep, say, moves the poses)
                "last_pose_apart_m": float(np.linalg.norm(icp.last_pose[:3, 3] - est[-1][:3, 3])),
                "load": load,
                "stage_frames_per_s": len(reader) / stage[0],
                "bare_frames_per_s": len(reader) / bare[0],
                "ratio_wall": bare[0] / stage[0],
                "ratio_cpu": bare[1] / stage[1],
                "first_motion_s": search[0],
                "ratio_wall_after_first_motion": bare[0] / (stage[0] - search[0]),
            }
        )
    job = OdometryJob(
        name="odo-town",
        log=str(path),
        method="kiss-icp",
        num_classes=len(tax),
        taxonomy="carla",
        filter_dynamic=True,
        max_per_class=100_000,
        seed=0,
    )
    t0 = time.perf_counter()
    task = odometry_task(job)
    task_seconds = time.perf_counter() - t0
    mean = {k: float(np.mean([r[k] for r in out["rounds"]])) for k in out["rounds"][0]}
    return {
        **out,
        "points_per_frame": float(np.mean(reader.n_points)),
        "registered_per_frame": float(np.mean([len(x) for x in inputs])),
        "stage_frames_per_s": mean["stage_frames_per_s"],
        "bare_frames_per_s": mean["bare_frames_per_s"],
        "ratio": mean["ratio_wall"],
        "ratio_cpu": mean["ratio_cpu"],
        "ratio_after_first_motion": mean["ratio_wall_after_first_motion"],
        "task_frames_per_s_alone": len(reader) / task_seconds,
        "task_same_poses": bool(np.allclose(task["estimate"], reader.poses[0] @ est, atol=1e-9)),
        **trajectory_errors(relative_to_first(reader.poses), est),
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


def _bare_entries(fa, fab, wa, wab, n):
    """x and x* by np.bincount alone: A's entries, A's and B's, weighted by their points."""
    return np.bincount(fa, weights=wa, minlength=n), np.bincount(fab, weights=wab, minlength=n)


def _bare_points(pa, pab, n):
    """x and x* by np.bincount of the points themselves (each at its entry's bin)."""
    return np.bincount(pa, minlength=n), np.bincount(pab, minlength=n)


def bench_binning(work: Path, every: int = 2, repeats: int = 3) -> dict:
    """The BEV stage (`CountsBinner`: one sample's x and x* of every copy, from the window
    maps and the present pose) against a bare np.bincount of the same entries into the same
    (cell, class) bins (x: A's entries, x*: A's and B's, weighted by their points; the cells
    computed beforehand, untimed, by the plain path's functions), on every `every`-th sample
    of an in-process accumulate (the `bev` recipe, one town, gt poses), timed in the same run
    (alternately, the best of `repeats` each);
    also a bare np.bincount of the window's points themselves (each entry's points, at its
    cell); and the CPU time of each part of the accumulation phase."""
    import bevbuild.accumulate.work as tasks
    from bevbuild.accumulate import accumulate
    from bevbuild.accumulate import augment as aug
    from bevbuild.accumulate.bev import FineMap, cell_index_xy, key_labels, world_to_ego_xy
    from bevbuild.accumulate.inputs import SweepReader
    from bevbuild.dataset import MapWriter
    from bevbuild.recipe import parse_recipe
    from bevbuild.workspace import Workspace

    town_log(work, "bev-town-1", 1, 250, 32, 1024)
    ws = work / "binning-ws"  # its own workspace: the logs linked, the datasets its own
    (ws / "logs").mkdir(parents=True, exist_ok=True)
    if not (ws / "logs" / "bev-town-1").exists():
        (ws / "logs" / "bev-town-1").symlink_to(work / "logs" / "bev-town-1")
    parts = {"reading": 0.0, "sweep maps": 0.0, "window maps": 0.0, "binning": 0.0}
    parts.update({"writing": 0.0, "(this benchmark's baselines)": 0.0})
    timed = {"samples": 0, "stage": [0.0, 0.0], "entries": [0.0, 0.0], "points": [0.0, 0.0]}
    sizes = {"entries": 0, "points": 0}

    def clock(name, fn):
        def run(*args, **kw):
            c0 = time.process_time()
            try:
                return fn(*args, **kw)
            finally:
                parts[name] += time.process_time() - c0

        return run

    def bins(m: FineMap, pose, copy, grid, depth) -> np.ndarray:
        x, y = world_to_ego_xy(*m.centroid_xy(), pose)
        if aug.is_identity(copy):
            cells = cell_index_xy(x, y, grid.size, grid.resolution)
        else:
            x32, y32 = x.astype(np.float32), y.astype(np.float32)
            cells = aug.augmented_cells(x32, y32, copy, grid.span, grid.size, grid.resolution)
        flat = cells * depth + key_labels(m.keys)
        flat[cells < 0] = grid.size * grid.size * depth  # one bin for what is outside
        return flat

    def both(fn, *args):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        return out, time.perf_counter() - t0, time.process_time() - c0

    class Binner(tasks.CountsBinner):
        calls = 0

        def __call__(self, a_map, b_map, pose, params):
            (p, f, sat), wall, cpu = both(super().__call__, a_map, b_map, pose, params)
            parts["binning"] += cpu
            Binner.calls += 1
            if Binner.calls % every:
                return p, f, sat
            c0 = time.process_time()
            try:
                return self._baselines(a_map, b_map, pose, params, (p, f, sat), wall, cpu)
            finally:
                parts["(this benchmark's baselines)"] += time.process_time() - c0

        def _baselines(self, a_map, b_map, pose, params, maps, wall, cpu):
            """The stage's binning again and the bare bincounts, alternately `repeats` times,
            the best of each (load on a shared machine comes and goes)."""
            p, f, _ = maps
            g, depth = self.grid, self.depth
            n = g.size * g.size * depth + 1
            w = [m.count.astype(np.float64) for m in (a_map, b_map)]
            wab = np.concatenate(w)
            flats, points = [], []
            for copy in params:
                fa, fb = (bins(m, pose, copy, g, depth) for m in (a_map, b_map))
                flats.append((fa, np.concatenate([fa, fb])))
                pa = np.repeat(fa, a_map.count)
                points.append((pa, np.concatenate([pa, np.repeat(fb, b_map.count)])))
            best = {"stage": [wall, cpu], "entries": [np.inf, np.inf], "points": [np.inf] * 2}
            for _ in range(repeats):
                runs = (
                    ("stage", lambda: super(Binner, self).__call__(a_map, b_map, pose, params)),
                    ("entries", lambda: [_bare_entries(a, ab, w[0], wab, n) for a, ab in flats]),
                    ("points", lambda: [_bare_points(a, ab, n) for a, ab in points]),
                )
                for name, run in runs:
                    out, wall, cpu = both(run)
                    best[name] = [min(best[name][0], wall), min(best[name][1], cpu)]
                    if name == "entries" and timed["samples"] == 0:  # the same counts
                        for c, (x, xs) in enumerate(out):
                            np.testing.assert_array_equal(x[:-1], p[c].reshape(-1))
                            np.testing.assert_array_equal(xs[:-1], f[c].reshape(-1))
            timed["samples"] += 1
            for name, (wall, cpu) in best.items():
                timed[name][0] += wall
                timed[name][1] += cpu
            sizes["entries"] += sum(len(ab) for _, ab in flats)
            sizes["points"] += sum(len(ab) for _, ab in points)
            return maps

    saved = (tasks.CountsBinner, tasks.sweep_map, FineMap.combined, MapWriter.write)
    saved_read = SweepReader.__getitem__
    tasks.CountsBinner = Binner
    tasks.sweep_map = clock("sweep maps", tasks.sweep_map)
    FineMap.combined = clock("window maps", FineMap.combined)
    MapWriter.write = clock("writing", MapWriter.write)
    SweepReader.__getitem__ = clock("reading", SweepReader.__getitem__)
    try:
        load = os.getloadavg()[0]
        recipe = parse_recipe(_recipe({"train": ["bev-town-1"]}, workers=1), "bench")
        result = accumulate(Workspace(ws), recipe, progress=False)
    finally:
        tasks.CountsBinner, tasks.sweep_map, FineMap.combined, MapWriter.write = saved
        SweepReader.__getitem__ = saved_read
    seq = result["sequences"]["bev-town-1"]
    parts["other"] = seq["cpu_seconds"] - sum(parts.values())
    stage, entries, points = timed["stage"], timed["entries"], timed["points"]
    return {
        "load_before": load,
        "load_after": os.getloadavg()[0],
        "samples": seq["samples"],
        "presents_timed": timed["samples"],
        "entries_per_sample": sizes["entries"] / (timed["samples"] * 5),
        "points_per_sample": sizes["points"] / (timed["samples"] * 5),
        "stage_ms_per_present": 1e3 * stage[0] / timed["samples"],
        "bare_entries_ms_per_present": 1e3 * entries[0] / timed["samples"],
        "bare_points_ms_per_present": 1e3 * points[0] / timed["samples"],
        "stage_over_bare_entries": stage[0] / entries[0],
        "stage_over_bare_entries_cpu": stage[1] / entries[1],
        "stage_over_bare_points": stage[0] / points[0],
        "stage_over_bare_points_cpu": stage[1] / points[1],
        "phase_cpu_seconds": {"total": seq["cpu_seconds"], **parts},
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
        "accumulate": _recipe({}, poses="kiss-icp")["accumulate"],  # as paper.toml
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
    "binning": bench_binning,
    "memory": bench_memory,
    "paper": bench_paper,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="*", default=["odometry", "bev", "binning", "memory"])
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
