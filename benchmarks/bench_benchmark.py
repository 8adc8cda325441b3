"""Speed of `bevbuild benchmark` (protocol 2): scoring the trained model's draws through the
protocol's optional `sample_head` fast path (HeadDraws: scores in the head's width channels)
against scoring its whole D-channel maps (`sample`), on a workspace's model and datasets.

    .venv/bin/python benchmarks/bench_benchmark.py                      # ./workspace (make demo)
    .venv/bin/python benchmarks/bench_benchmark.py --workspace W --pipeline quickstart \\
        --split highway --maps 8 --samples 32

Both paths score the same draws (the same seed) of the same maps with `score_split`, the
baselines beside them; the script prints seconds per scored map for each, their ratio, the
largest difference of the mIoU tables (zero unless a similarity lies within float rounding of
its threshold), and the model's sampling latency (one map alone, and N draws batched).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from bevbuild.benchmark import predictors
from bevbuild.benchmark.inputs import SplitReader, evenly_spaced, read_inputs
from bevbuild.benchmark.predictors import predictor_method
from bevbuild.benchmark.scoring import Method, score_split, split_latency
from bevbuild.model import load_predictor
from bevbuild.model.predictor import HVAEPredictor
from bevbuild.recipe import load_recipe
from bevbuild.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workspace", default="workspace")
    ap.add_argument("--pipeline", default="quickstart")
    ap.add_argument("--split", default="urban")
    ap.add_argument("--maps", type=int, default=8, help="evaluation samples scored")
    ap.add_argument("--samples", type=int, default=32, help="draws per map (N)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"load average {os.getloadavg()[0]:.2f}, torch threads {torch.get_num_threads()}")

    recipe = load_recipe(args.pipeline)
    ws = Workspace(args.workspace)
    inputs = read_inputs(ws, recipe, list(recipe.benchmark.queries))
    model = HVAEPredictor(load_predictor(ws.model(recipe.model.name), device="cpu"))
    reader = SplitReader(ws.dataset(args.split))
    indices = evenly_spaced(len(reader), args.maps)
    f = model.downsample
    whole = Method("hvae", lambda _i, x, _s, n: model.sample(x, n), f)
    variants = {"head (sample_head)": predictor_method("hvae", model), "whole maps": whole}
    baselines = [predictor_method(b, predictors.baseline(b)) for b in predictors.BASELINES]
    seconds, miou = {}, {}
    for method in variants.values():  # warm-up: first calls allocate and open the stores
        score_split(reader, [method], inputs.queries, args.samples, indices[:1])
    for name, method in variants.items():
        torch.manual_seed(recipe.seed)
        t0 = time.perf_counter()
        summary, _, _ = score_split(reader, [method], inputs.queries, args.samples, indices)
        seconds[name] = (time.perf_counter() - t0) / len(indices)
        miou[name] = summary["hvae"]["miou"]
    t0 = time.perf_counter()
    score_split(reader, baselines, inputs.queries, args.samples, indices)
    base_s = (time.perf_counter() - t0) / len(indices)
    head, whole_s = seconds.values()
    print(f"\n{args.split}: {len(indices)} maps, N = {args.samples}, downsample {f}")
    print("| scoring | s per map (N draws, scored) | ratio to whole maps |")
    print("| --- | --- | --- |")
    for name, s in seconds.items():
        print(f"| {name} | {s:.3f} | {s / whole_s:.2f} |")
    print(f"| baselines (present, nearest), one draw each | {base_s:.3f} | |")
    a, b = miou.values()
    diff = max(
        abs(x - y)
        for m in ("all", "unobs")
        for x, y in zip(a[m], b[m], strict=True)
        if x is not None and y is not None
    )
    print(f"largest mIoU difference between the two: {diff:.4f} points")
    lat = split_latency(model, reader, indices, f, args.samples, "cpu")
    print(
        f"sampling latency: {lat['one_map']:.4f} s for one map alone,"
        f" {lat['batched_per_map']:.4f} s per map batched (N = {args.samples})"
    )


if __name__ == "__main__":
    main()
