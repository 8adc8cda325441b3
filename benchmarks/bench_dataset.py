"""Speed of reading training maps: `BevDataset` in counts mode normalises each cell by
|counts @ E|, taken from the C x C Gram matrix of E, against forming the D-dim map for the
norm (the earlier implementation, reproduced here as the baseline).

    .venv/bin/python benchmarks/bench_dataset.py --dataset workspace/bev/train.zarr

Prints milliseconds per item (x and x*) for both, their ratio and the largest difference.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bevbuild.model.data import BevDataset


def d_dim_norm(ds, m: np.ndarray) -> np.ndarray:
    """The baseline: |m @ E| from the (H, W, D) map."""
    norm = np.linalg.norm(m @ ds.embedding_table.numpy(), axis=-1, keepdims=True)
    out = np.divide(m, norm, out=np.zeros_like(m), where=norm > 0)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="workspace/bev/train.zarr")
    ap.add_argument("--items", type=int, default=100)
    ap.add_argument("--downsample", type=int, default=2)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}")
    ds = BevDataset(args.dataset, downsample=args.downsample, mode="counts")
    picks = np.linspace(0, len(ds) - 1, min(args.items, len(ds))).round().astype(int)
    maps = [m for i in picks for m in ds.stored_maps(int(i))]  # read once: time the conversion only
    timings, diff = {}, 0.0
    for name, convert in (("Gram", ds.convert), ("D-dim", lambda m: d_dim_norm(ds, m))):
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for m in maps:
                convert(m)
            best = min(best, time.perf_counter() - t0)
        timings[name] = 2 * best / len(maps) * 1e3  # two maps an item
    for m in maps[:20]:
        diff = max(diff, float(np.abs(ds.convert(m) - d_dim_norm(ds, m)).max()))
    grid = ds.grid_size
    print(f"{len(picks)} items, {grid} x {grid}, C = {ds.num_classes}, D = {ds.dim}")
    print("| norm | ms an item (x, x*) | ratio to D-dim |")
    print("| --- | --- | --- |")
    for name, ms in timings.items():
        print(f"| {name} | {ms:.2f} | {ms / timings['D-dim']:.2f} |")
    print(f"largest difference: {diff:.2e}")


if __name__ == "__main__":
    main()
