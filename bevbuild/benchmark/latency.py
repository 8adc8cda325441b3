"""Sampling time of the predictor under test, as results.json and table.md report it (not a
metric: a measurement of the machine, left out of behaviour comparisons)."""

from __future__ import annotations

import time

import torch

LATENCY_MAPS = 2  # samples whose sampling is timed per split


def sampling_latency(predictor, xs: list[torch.Tensor], n: int, device) -> dict | None:
    """Seconds per map of `predictor.sample` (whole D-channel maps, as a user draws them):
    one map alone (n = 1) and n draws of a map in one batched call; None without maps."""
    if not xs:
        return None
    cuda = torch.device(device).type == "cuda"

    def timed(x, k):
        t0 = time.perf_counter()
        predictor.sample(x, k)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    one = sum(timed(x, 1) for x in xs) / len(xs)
    batched = sum(timed(x, n) for x in xs) / (len(xs) * n)
    return {"one_map": round(one, 6), "batched_per_map": round(batched, 6), "n": n}


def split_latency(predictor, reader, indices, f: int, n: int, device) -> dict | None:
    """`sampling_latency` on x (pooled by f) of the first LATENCY_MAPS scored samples."""
    xs = [reader.sample(i, [f], device)[2][f] for i in indices[:LATENCY_MAPS]]
    return sampling_latency(predictor, xs, n, device)
