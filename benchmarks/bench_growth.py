"""How cost grows with size. Results: benchmarks/README.md, "How cost grows".

    .venv/bin/python benchmarks/bench_growth.py [--frames 100 200 400 800] [--grids 64 128 256 512]

- generate: wall time of `generate_sequence` (world build included) of a town (seed 1) with a
  32 x 1024 sensor, against the number of frames.
- accumulate: wall time of `accumulate` (gt poses, the quickstart's 128 x 128 grid at 0.5 m,
  past 20 m, future 40 m, spacing 5 m, 4 augmented copies, workers = 1) on those same logs.
- bev: time of binning one sample (x and x* of the identity and 4 augmented copies, as the
  accumulate stage bins each sample: `binning.bin_sample`) against the grid size at a
  fixed extent of 80 m (resolution 80 m / grid), from the same window maps each time (one
  window of the longest log, fine cell 0.078 m = the paper's 0.3125 m / 4): the points
  binned stay the same, only the number of cells grows.

Each is timed in wall-clock and in CPU seconds of the process (all its threads: open3d's ray
casts, the log writer): on a machine other work shares, CPU time moves far less with the load
than wall time does. Each figure is given as a ratio to the smallest size measured in the
same run, with a least-squares line (slope, intercept) and the log-log exponent (1 =
linear). The sizes alternate over --rounds and the least time of each size is kept.
Writes benchmarks/growth.png and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

EXTENT_M = 80.0  # the bev part's fixed grid extent
FINE_M = 0.3125 / 4  # and its fine map cell
COPIES = 4
SENSOR = (32, 1024)


def timed(fn, *args, **kwargs):
    """(fn's result, wall seconds, CPU seconds of this process, all its threads)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


def generate(frames: int, out: Path) -> dict:
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    return generate_sequence(
        SequenceSpec(name=out.name, scenario="town", seed=1, frames=frames),
        SensorConfig(channels=SENSOR[0], azimuth_steps=SENSOR[1]),
        out,
    )


def _recipe(name: str):
    from bevbuild.recipe import parse_recipe

    acc = {
        "poses": "gt",
        "grid_size": 128,
        "resolution_m": 0.5,
        "past_horizon_m": 20.0,
        "future_horizon_m": 40.0,
        "spacing_m": 5.0,
        "workers": 1,
        "augment": {"copies": COPIES},
    }
    data = {"name": "growth", "taxonomy": "carla", "splits": {"train": [name]}, "accumulate": acc}
    return parse_recipe(data, "bench_growth")


def accumulate_log(work: Path, name: str) -> dict:
    from bevbuild.accumulate import accumulate
    from bevbuild.workspace import Workspace

    return accumulate(Workspace(work), _recipe(name), progress=False)


def window_maps(log_dir: Path):
    """(A, B, present pose, classes): the fine maps of the middle sample window of a log, built
    as the accumulate stage builds them (points filtered by height and label)."""
    from bevbuild.accumulate.bev import FineMap
    from bevbuild.accumulate.inputs import mount_height
    from bevbuild.accumulate.odometry import travelled
    from bevbuild.accumulate.samples import select_windows
    from bevbuild.accumulate.sweeps import SweepFilter, sweep_map
    from bevbuild.logs import LogReader
    from bevbuild.recipe import AccumulateConfig
    from bevbuild.taxonomy import Taxonomy

    cfg = AccumulateConfig()
    reader = LogReader(log_dir)
    poses = reader.poses
    w = select_windows(travelled(poses), cfg.past_horizon_m, cfg.future_horizon_m, 5.0)
    k = len(w) // 2
    s, p, e = int(w.start[k]), int(w.present[k]), int(w.end[k])
    tax = Taxonomy.load("carla")
    points = SweepFilter(
        mode="counts",
        mount_height=mount_height(reader.meta, reader[0].xyz),
        max_height=cfg.max_height_m,
        lookup=tax.index_of(np.arange(int(tax.ids.max()) + 2)),
        keep=np.ones(len(tax), bool),
        dynamic=tax.query_embedding("dynamic"),
        tau=None,
        period_s=0.1,  # (no deskewing here)
    )
    maps = {i: sweep_map(reader[i], poses[i], points, FINE_M) for i in range(s, e + 1)}
    empty = FineMap.empty(FINE_M)
    a_map = empty.combined([maps[i] for i in range(s, p + 1)], [])
    b_map = empty.combined([maps[i] for i in range(p + 1, e + 1)], [])
    return a_map, b_map, poses[p], len(tax)


def bin_sample(maps, grid_size: int):
    """x and x* of the identity and COPIES augmented copies, at grid_size over EXTENT_M."""
    from bevbuild.accumulate.augment import IDENTITY, sample_augmentations
    from bevbuild.accumulate.bev import Grid
    from bevbuild.accumulate.binning import bin_sample
    from bevbuild.recipe import AugmentConfig

    a_map, b_map, pose, classes = maps
    grid = Grid(grid_size, EXTENT_M / grid_size, FINE_M)
    rng = np.random.default_rng(0)
    params = np.vstack([IDENTITY, sample_augmentations(rng, COPIES, AugmentConfig(), EXTENT_M)])
    return bin_sample(a_map, b_map, pose, params, grid, classes, dense=False)


def fit(sizes, seconds) -> dict:
    """Least-squares line seconds = slope * size + intercept, and the log-log exponent."""
    x, y = np.asarray(sizes, float), np.asarray(seconds, float)
    slope, intercept = np.polyfit(x, y, 1)
    exponent = np.polyfit(np.log(x), np.log(y), 1)[0]
    return {"slope": float(slope), "intercept": float(intercept), "exponent": float(exponent)}


def warm_up(work: Path) -> None:
    """Generate and accumulate a short sequence once, untimed, so that no timed run pays for
    the imports and first calls (importing open3d and highway-env takes seconds)."""
    import shutil

    generate(100, work / "logs" / "warm-up")
    accumulate_log(work, "warm-up")
    shutil.rmtree(work / "logs" / "warm-up")


def run(frames: list[int], grids: list[int], rounds: int, work: Path) -> dict:
    import shutil

    warm_up(work)
    logs = work / "logs"
    times: dict[str, dict[int, list]] = {
        "generate": {f: [] for f in frames},
        "accumulate": {f: [] for f in frames},
        "bev": {g: [] for g in grids},
    }
    samples: dict[int, int] = {}
    entries = observed = None
    for r in range(rounds):
        for f in frames:
            out = logs / f"town-{f}"
            out_r = out if r == 0 else logs / f"round{r}" / f"town-{f}"
            _, wall, cpu = timed(generate, f, out_r)
            times["generate"][f].append((wall, cpu))
            if r:
                shutil.rmtree(out_r)  # the logs of round 0 serve every accumulate
            result, a_wall, a_cpu = timed(accumulate_log, work, out.name)
            times["accumulate"][f].append((a_wall, a_cpu))
            samples[f] = result["splits"]["train"]["samples"]
            print(
                f"round {r}, {f} frames: generate {wall:.1f} s ({cpu:.1f} CPU-s), accumulate "
                f"{a_wall:.1f} s ({a_cpu:.1f} CPU-s, {samples[f]} samples); "
                f"load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
        maps = window_maps(logs / f"town-{max(frames)}")
        entries = len(maps[0]) + len(maps[1])
        for g in grids:
            for _ in range(3):
                (_, futures, _), wall, cpu = timed(bin_sample, maps, g)
                times["bev"][g].append((wall, cpu))
            observed = int(futures[0].any(axis=-1).sum())
            best = min(times["bev"][g][-3:])
            print(
                f"round {r}, grid {g}: bev {best[0] * 1e3:.1f} ms a sample "
                f"({best[1] * 1e3:.1f} CPU-ms), {entries} map entries, {observed} cells of x* "
                "observed",
                flush=True,
            )
    best = {
        stage: {
            n: {"wall": min(w for w, _ in v), "cpu": min(c for _, c in v)} for n, v in t.items()
        }
        for stage, t in times.items()
    }
    units = {"generate": frames, "accumulate": frames, "bev": [g * g for g in grids]}
    fits = {
        stage: {
            clock: fit(units[stage], [b[clock] for b in best[stage].values()])
            for clock in ("cpu", "wall")
        }
        for stage in best
    }
    return {
        "frames": frames,
        "grids": grids,
        "samples": samples,
        "bev_map_entries": entries,
        "times": times,
        "best": best,
        "fits": fits,
    }


def table(res: dict) -> str:
    rows = [
        "| stage | size | wall | CPU | CPU per unit | CPU per added unit | size ratio | CPU ratio "
        "| wall ratio |",
        "| --- " * 9 + "|",
    ]
    for stage in ("generate", "accumulate", "bev"):
        sizes = res["grids"] if stage == "bev" else res["frames"]
        t = res["best"][stage]
        n0 = sizes[0]
        for k, n in enumerate(sizes):
            c, w = t[n]["cpu"], t[n]["wall"]
            prev = sizes[k - 1] if k else None
            if stage == "bev":
                size, ratio = f"{n} x {n}", (n / n0) ** 2
                unit = f"{c / (n * n) * 1e9:.0f} ns/cell"
                step = (
                    f"{(c - t[prev]['cpu']) / (n * n - prev * prev) * 1e9:.0f} ns/cell"
                    if k
                    else "—"
                )
                wall, cpu = f"{w * 1e3:.1f} ms", f"{c * 1e3:.1f} ms"
            else:
                size, ratio = f"{n} frames", n / n0
                unit = f"{c / n * 1e3:.1f} ms/frame"
                step = f"{(c - t[prev]['cpu']) / (n - prev) * 1e3:.1f} ms/frame" if k else "—"
                wall, cpu = f"{w:.1f} s", f"{c:.1f} s"
                if stage == "accumulate":
                    size += f" ({res['samples'][n]} samples)"
            rows.append(
                f"| {stage} | {size} | {wall} | {cpu} | {unit} | {step} | {ratio:.0f} "
                f"| {t[n]['cpu'] / t[n0]['cpu']:.2f} | {t[n]['wall'] / t[n0]['wall']:.2f} |"
            )
    rows += [
        "",
        "| stage | clock | slope | intercept | log-log exponent |",
        "| --- | --- | --- | --- | --- |",
    ]
    for stage in ("generate", "accumulate", "bev"):
        for clock in ("cpu", "wall"):
            ft = res["fits"][stage][clock]
            if stage == "bev":
                what = "bev (s vs cells)"
                slope, icpt = f"{ft['slope'] * 1e9:.0f} ns/cell", f"{ft['intercept'] * 1e3:.1f} ms"
            else:
                what = f"{stage} (s vs frames)"
                slope, icpt = f"{ft['slope'] * 1e3:.1f} ms/frame", f"{ft['intercept']:.2f} s"
            rows.append(f"| {what} | {clock} | {slope} | {icpt} | {ft['exponent']:.2f} |")
    return "\n".join(rows)


def figure(res: dict, path: Path) -> None:
    from bevbuild.plotting import pyplot

    plt = pyplot()

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    panels = (
        (left, ("generate", "accumulate"), np.asarray(res["frames"], float), 1.0),
        (right, ("bev",), np.asarray([g * g for g in res["grids"]], float), 1e3),
    )
    colours = {"generate": "tab:blue", "accumulate": "tab:orange", "bev": "tab:green"}
    for ax, stages, x, scale in panels:
        line = np.linspace(0, x.max(), 50)
        for stage in stages:
            b = list(res["best"][stage].values())
            ft = res["fits"][stage]["cpu"]
            c = colours[stage]
            label = f"{stage}, CPU (exponent {ft['exponent']:.2f})"
            ax.plot(x, [v["cpu"] * scale for v in b], "o", color=c, label=label)
            wall = [v["wall"] * scale for v in b]
            ax.plot(x, wall, "o", mfc="none", color=c, label=f"{stage}, wall")
            ax.plot(line, (ft["slope"] * line + ft["intercept"]) * scale, "-", color=c, alpha=0.6)
        ax.set_xlim(0)
        ax.set_ylim(0)
        ax.legend(fontsize=8)
    left.set_xlabel(f"frames (town, {SENSOR[0]} x {SENSOR[1]} sensor)")
    left.set_ylabel("seconds")
    left.set_title("generate-world and accumulate against frames")
    ticks, labels, last = [], [], np.inf
    for g in sorted(res["grids"], reverse=True):  # no labels closer than 6 % of the axis
        ticks.append(g * g)
        labels.append(f"{g}²" if last - g * g > 0.06 * max(ticks) else "")
        last = g * g if labels[-1] else last
    right.set_xticks(ticks, labels)
    right.set_xlabel(f"grid cells (fixed {EXTENT_M:.0f} m extent)")
    right.set_ylabel(f"ms a sample (x, x*; 1 + {COPIES} copies)")
    right.set_title("BEV binning against grid size")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 200, 400, 800])
    parser.add_argument("--grids", type=int, nargs="+", default=[64, 128, 256, 512])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--figure", type=Path, default=HERE / "growth.png")
    args = parser.parse_args()
    print(f"cpus: {os.cpu_count()}, load: {os.getloadavg()}", flush=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-growth-") as tmp:
        res = run(sorted(args.frames), sorted(args.grids), args.rounds, Path(tmp))
    res["load_end"] = os.getloadavg()
    res["wall_s"] = time.perf_counter() - t0
    figure(res, args.figure)
    print(json.dumps(res, indent=1, default=str))
    print(table(res))
    print(f"figure: {args.figure}; {res['wall_s']:.0f} s; load at the end: {res['load_end']}")


if __name__ == "__main__":
    main()
