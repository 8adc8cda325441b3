"""Batched prediction: `--batch-size B` gives the predictor under test B maps in one call,
and the scores are those of one map a call (for draws that depend only on their own map),
through `sample` and through the `sample_head` fast path."""

from __future__ import annotations

import json

import pytest
import torch
from fixtures.bench import bench_copy_workspace, bench_make_workspace, bench_recipe

from bevbuild import benchmark as bm
from bevbuild.cli import main
from bevbuild.thresholds import fit_thresholds

CALLS: list[int] = []


class Rolling:
    """Draw j of a map is the map rolled by 1 - j cells: a different set for every map,
    independent of its batch. Records the batch sizes it is called with."""

    downsample = 1

    def sample(self, x, n):
        CALLS.append(x.shape[0])
        return torch.stack([torch.roll(x, shifts=1 - j, dims=-1) for j in range(n)], dim=1)


class RollingHead(Rolling):
    """The same draws through the fast path: features x rolled, the identity as the head."""

    def sample_head(self, x, n):
        d = self.sample(x, n)
        return d, torch.eye(x.shape[1]), torch.zeros(x.shape[1])


@pytest.fixture(scope="module")
def scored_ws(tmp_path_factory):
    ws = bench_make_workspace(tmp_path_factory.mktemp("batch"), train=10, evaluation=5, grid=16)
    fit_thresholds(ws, bench_recipe(), progress=False)
    return ws


def _scores(results: dict) -> dict:
    methods = results["splits"]["urban"]["methods"]
    return {
        name: {k: v for k, v in m.items() if k not in ("latency", "seconds_per_sample")}
        for name, m in methods.items()
    }


@pytest.mark.parametrize("predictor", [Rolling, RollingHead])
def test_a_batch_of_maps_scores_as_one_map_a_call(scored_ws, tmp_path, predictor):
    ws = bench_copy_workspace(scored_ws, tmp_path / "ws")
    recipe = bench_recipe(benchmark={"samples": 4, "figures": 1})
    CALLS.clear()
    one = bm.benchmark(ws, recipe, predictor=predictor(), progress=False, report=False)
    assert set(CALLS) == {1}
    CALLS.clear()
    three = bm.benchmark(
        ws, recipe, predictor=predictor(), progress=False, report=False, batch_size=3
    )
    # 5 urban samples: a batch of 3, then one of 2 (the latency timing calls with 1 map)
    assert CALLS[:2] == [3, 2] and three["batch_size"] == 3
    assert _scores(one) == _scores(three)


def test_batch_size_from_the_command_line_and_the_recipe(scored_ws, tmp_path):
    ws = bench_copy_workspace(scored_ws, tmp_path / "ws")
    bench_recipe(benchmark={"samples": 2, "figures": 0, "batch_size": 2}).write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml"), "benchmark", "-q"]
    assert main([*args, "--predictor", "nearest"]) == 0
    assert json.loads((ws.report("nearest") / "results.json").read_text())["batch_size"] == 2
    assert main([*args, "--predictor", "nearest", "--batch-size", "4"]) == 0
    assert json.loads((ws.report("nearest") / "results.json").read_text())["batch_size"] == 4
    assert main([*args, "--predictor", "nearest", "--batch-size", "0"]) == 2
