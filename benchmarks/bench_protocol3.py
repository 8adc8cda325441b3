"""What protocol 3 (the set of draws) and the `jitter` control add to `bevbuild benchmark`:
the workspace's model and the baselines scored on the same maps three ways, in one process,
alternating, with the same seed:

- protocol 2: the model, `present` and `nearest`, without protocol 3's accumulators (the
  baseline, what the stage did before);
- protocol 3: the same methods with the set-of-draws metrics;
- protocol 3 + jitter: what `bevbuild benchmark` now scores.

It also times the model's sampling alone (its draws, not scored), so the stage's time splits
into sampling and scoring. Times are CPU seconds of this process (time.process_time), which
move less with the machine's load than wall time; the wall time is printed beside them.

    .venv/bin/python benchmarks/bench_protocol3.py --workspace WS --split urban --maps 16
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from bevbuild.benchmark import predictors, scoring
from bevbuild.benchmark.inputs import SplitReader, evenly_spaced, read_inputs
from bevbuild.benchmark.predictors import predictor_method
from bevbuild.benchmark.scoring import score_split
from bevbuild.model import load_predictor
from bevbuild.model.predictor import HVAEPredictor
from bevbuild.recipe import load_recipe
from bevbuild.workspace import Workspace


class _NoSampleSet:
    """Protocol 2 alone: the set-of-draws accumulator replaced by one that does nothing."""

    def __init__(self, *_args):
        pass

    def update(self, *_args):
        pass

    def compute(self, *_args):
        return {}


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return time.process_time() - c0, time.perf_counter() - w0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workspace", default="workspace")
    ap.add_argument("--pipeline", default="quickstart")
    ap.add_argument("--split", default="urban")
    ap.add_argument("--maps", type=int, default=16, help="evaluation samples scored")
    ap.add_argument("--samples", type=int, default=32, help="draws per map (N)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of the variants")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}, torch threads {torch.get_num_threads()}")
    recipe = load_recipe(args.pipeline)
    ws = Workspace(args.workspace)
    inputs = read_inputs(ws, recipe, list(recipe.benchmark.queries))
    model = HVAEPredictor(load_predictor(ws.model(recipe.model.name), device="cpu"))
    reader = SplitReader(ws.dataset(args.split))
    indices = evenly_spaced(len(reader), args.maps)
    seed = recipe.seed

    def methods(with_jitter: bool):
        names = [b for b in predictors.BASELINES if with_jitter or b != "jitter"]
        base = [predictor_method(b, predictors.baseline(b, seed, reader.embedding_table))
                for b in names]  # fmt: skip
        return [predictor_method("hvae", model), *base]

    def run(with_set: bool, with_jitter: bool):
        scoring.SampleSet = real if with_set else _NoSampleSet
        torch.manual_seed(seed)
        return score_split(reader, methods(with_jitter), inputs.queries, args.samples, indices)

    def sampling():
        torch.manual_seed(seed)
        head = predictor_method("hvae", model)
        for i in indices:
            x = reader.sample(i, [model.downsample], "cpu")[2][model.downsample]
            head.draw(i, x, 0, args.samples)

    real = scoring.SampleSet
    variants = {
        "protocol 2 (model, present, nearest)": (False, False),
        "protocol 3": (True, False),
        "protocol 3 + jitter (the stage now)": (True, True),
    }
    run(True, True)  # warm-up: first calls allocate and open the stores
    cpu = {name: [] for name in variants}
    wall = {name: [] for name in variants}
    sample_cpu, sample_wall = [], []
    for _ in range(args.rounds):
        for name, flags in variants.items():
            c, w, _ = _timed(lambda flags=flags: run(*flags))
            cpu[name].append(c / len(indices))
            wall[name].append(w / len(indices))
        c, w, _ = _timed(sampling)
        sample_cpu.append(c / len(indices))
        sample_wall.append(w / len(indices))
    scoring.SampleSet = real
    base = min(cpu["protocol 2 (model, present, nearest)"])
    print(f"\n{args.split}: {len(indices)} maps, N = {args.samples}, {args.rounds} rounds")
    print("| variant | CPU s a map (best round) | wall s a map | ratio to protocol 2 (CPU) |")
    print("| --- | --- | --- | --- |")
    for name in variants:
        c = min(cpu[name])
        print(f"| {name} | {c:.3f} | {min(wall[name]):.3f} | {c / base:.3f} |")
    s = min(sample_cpu)
    print(f"| the model's sampling alone (N draws a map) | {s:.3f} | {min(sample_wall):.3f} |"
          f" {s / base:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
