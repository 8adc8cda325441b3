"""Speed of `bevbuild benchmark`: scoring draws in the head's width channels (HeadDraws)
against scoring the whole D-channel maps, on a workspace's trained model and datasets.

    .venv/bin/python benchmarks/bench_benchmark.py                      # ./workspace (make demo)
    .venv/bin/python benchmarks/bench_benchmark.py --workspace W --pipeline quickstart \\
        --split highway --maps 8 --samples 32

Both paths score the same draws (the same seed) of the same maps with `score_split`; the
script prints seconds per scored map for each, their ratio, the largest difference of the
mIoU tables (zero unless a similarity lies within float rounding of its threshold), and the
model's full-map sampling latency.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from bevbuild import benchmark as bm
from bevbuild.model import load_predictor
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
    inputs = bm._inputs(ws, recipe, list(recipe.benchmark.queries))
    predictor = load_predictor(ws.model(recipe.model.name), device="cpu")
    pairs = bm._open_pairs(ws.dataset(args.split), predictor.downsample)
    table = bm._table(pairs)
    indices = bm.evenly_spaced(len(pairs), args.maps)
    variants = {
        "head (HeadDraws)": lambda inp, _x, n: bm.HeadDraws(*predictor.sample_features(inp, n)),
        "whole maps": lambda inp, _x, n: predictor.sample(inp, n),
    }
    seconds, miou = {}, {}
    for name, method in variants.items():
        torch.manual_seed(recipe.seed)
        t0 = time.perf_counter()
        summary, _ = bm.score_split(
            pairs,
            {"hvae": (method, False)},
            inputs,
            args.samples,
            table=table,
            model_input=bm._model_input(predictor, pairs),
            indices=indices,
        )
        seconds[name] = (time.perf_counter() - t0) / len(indices)
        miou[name] = summary["hvae"]["miou"]
    head, whole = seconds.values()
    print(f"\n{args.split}: {len(indices)} maps, N = {args.samples}, model {predictor.config.name}")
    print("| scoring | s per map (N draws, scored) | ratio to whole maps |")
    print("| --- | --- | --- |")
    for name, s in seconds.items():
        print(f"| {name} | {s:.3f} | {s / whole:.2f} |")
    a, b = miou.values()
    diff = max(abs(x - y) for m in ("all", "unobs") for x, y in zip(a[m], b[m], strict=True))
    print(f"largest mIoU difference between the two: {diff:.4f} points")
    latency = bm.sampling_latency(predictor, pairs, indices[:2], args.samples, "cpu")
    print(f"sampling latency (whole maps, batched N = {args.samples}): {latency:.4f} s per map")


if __name__ == "__main__":
    main()
