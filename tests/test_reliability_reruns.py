"""Per-split reruns: `bevbuild run` keys each output by the content of what it depends on,
so adding an evaluation split builds that split's dataset and reruns the benchmark only,
and touching a file reruns nothing."""

from __future__ import annotations

import copy
import os

from fixtures.recipes import TINY_WORLD

from bevbuild import runner
from bevbuild.recipe import parse_recipe
from bevbuild.workspace import Workspace

# test_runner's tiny world, with a third town to add as a split later
TINY = copy.deepcopy(TINY_WORLD)
TINY["name"] = "tiny-reruns"
TINY["world"]["sequences"].append({"name": "t-f", "scenario": "town", "seed": 102, "frames": 50})
TINY["train"] = {"steps": 2}
TINY["benchmark"] = {"samples": 2, "figures": 0}


def _run(ws, data):
    results = runner.run(ws, parse_recipe(data, "<tiny-reruns>"), progress=False)
    return {r.stage: (r.status, r.splits) for r in results}


def _stamp(path):
    """Every file's (relative path, mtime) under `path`: whether anything was rewritten."""
    return sorted((str(p.relative_to(path)), p.stat().st_mtime_ns) for p in path.rglob("*"))


def test_adding_an_evaluation_split_builds_only_that_split_and_the_benchmark(tmp_path):
    ws = Workspace(tmp_path / "ws")
    first = _run(ws, TINY)
    assert first["accumulate"] == ("ran", ["train", "urban"])
    assert {s: st for s, (st, _) in first.items()} == dict.fromkeys(runner.STAGE_NAMES, "ran")
    kept = {name: _stamp(ws.dataset(name)) for name in ("train", "urban")}
    model, thresholds = _stamp(ws.model("tiny")), ws.thresholds.stat().st_mtime_ns

    more = copy.deepcopy(TINY)
    more["splits"]["second"] = ["t-f"]
    again = _run(ws, more)
    assert again["accumulate"] == ("ran", ["second"])
    assert {s: st for s, (st, _) in again.items()} == {
        "world": "skipped",  # its section did not change: t-f was already generated
        "accumulate": "ran",
        "thresholds": "skipped",
        "train": "skipped",
        "benchmark": "ran",
    }
    assert {name: _stamp(ws.dataset(name)) for name in ("train", "urban")} == kept
    assert _stamp(ws.model("tiny")) == model and ws.thresholds.stat().st_mtime_ns == thresholds
    assert ws.dataset("second").is_dir()
    assert runner.recorded_key(ws.dataset("second")) is not None
    import json

    report = json.loads((ws.report("tiny") / "results.json").read_text())
    assert set(report["splits"]) == {"urban", "second"}

    # Touching a log changes its mtime, not its content: nothing reruns.
    log = ws.log("t-e") / "points.parquet"
    os.utime(log, ns=(1, 1))
    assert {s: st for s, (st, _) in _run(ws, more).items()} == dict.fromkeys(
        runner.STAGE_NAMES, "skipped"
    )
    # A changed log rebuilds the splits that read it, and what depends on them.
    changed = copy.deepcopy(more)
    changed["world"]["sequences"][1]["frames"] = 45  # t-e, in `urban`
    result = _run(ws, changed)
    assert result["accumulate"] == ("ran", ["urban"])
    assert result["thresholds"][0] == "skipped" and result["train"][0] == "skipped"
    assert result["benchmark"][0] == "ran"

    # `bevbuild accumulate` alone records the same keys: the next run builds no split again.
    import tomli_w

    from bevbuild.cli import main

    recipe = tmp_path / "changed.toml"
    recipe.write_text(tomli_w.dumps(changed))
    assert main(["-w", str(ws.root), "-p", str(recipe), "accumulate"]) == 0
    assert _run(ws, changed)["accumulate"] in (("skipped", None), ("ran", []))
