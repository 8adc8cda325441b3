"""`bevbuild run`: stages skipped while their recipe sections, inputs and outputs are
unchanged since their last complete run."""

from __future__ import annotations

import json
import os

import pytest
from fixtures.bench import (
    bench_copy_workspace,
    bench_make_workspace,
    bench_model_recipe,
    bench_recipe,
    bench_scene_counts,
    bench_write_dataset,
)
from fixtures.recipes import TINY_WORLD

from bevbuild import runner
from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.model.checkpoint import staging_dir


def _statuses(results):
    return {r.stage: r.status for r in results}


def _run(ws, recipe, **kw):
    return _statuses(runner.run(ws, recipe, only=["thresholds"], progress=False, **kw))


@pytest.fixture
def ws(tmp_path):
    return bench_make_workspace(tmp_path, train=6, evaluation=2, grid=16)


CFG = {"queries": ["road", "sidewalk"]}


def test_an_unchanged_stage_is_skipped_and_a_changed_section_reruns_it(ws):
    recipe = bench_recipe(thresholds=CFG)
    assert _run(ws, recipe) == {"thresholds": "ran"}
    mtime = ws.thresholds.stat().st_mtime_ns
    assert _run(ws, recipe) == {"thresholds": "skipped"}
    assert ws.thresholds.stat().st_mtime_ns == mtime
    # A section the stage does not read changes nothing; one it reads reruns it.
    assert _run(ws, bench_recipe(thresholds=CFG, benchmark={"samples": 4})) == {
        "thresholds": "skipped"
    }
    changed = bench_recipe(thresholds={**CFG, "member_fraction": 0.6})
    assert _run(ws, changed) == {"thresholds": "ran"}
    assert json.loads(ws.thresholds.read_text())["member_fraction"] == 0.6
    assert _run(ws, bench_recipe(thresholds=CFG, seed=3)) == {"thresholds": "ran"}
    assert _run(ws, bench_recipe(thresholds=CFG, seed=3), force=True) == {"thresholds": "ran"}


def test_a_changed_input_or_a_removed_output_reruns_the_stage(ws):
    recipe = bench_recipe(thresholds=CFG)
    assert _run(ws, recipe) == {"thresholds": "ran"}
    present, future = bench_scene_counts(6, 16, seed=9)
    bench_write_dataset(ws.dataset("train"), present, future)  # accumulate ran again
    assert _run(ws, recipe) == {"thresholds": "ran"}
    assert _run(ws, recipe) == {"thresholds": "skipped"}
    ws.thresholds.unlink()
    assert _run(ws, recipe) == {"thresholds": "ran"}
    assert ws.thresholds.is_file()


def test_an_interrupted_stage_leaves_no_stamp_and_runs_again(ws, monkeypatch):
    import bevbuild.thresholds.stage as th

    recipe = bench_recipe(thresholds=CFG)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(th, "write_histograms", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _run(ws, recipe)
    assert not ws.thresholds.exists()
    assert not (runner.stamps_dir(ws) / "thresholds.json").exists()
    monkeypatch.undo()
    assert _run(ws, recipe) == {"thresholds": "ran"}
    assert _run(ws, recipe) == {"thresholds": "skipped"}


def test_content_hashes_follow_the_bytes_not_the_mtimes(tmp_path):
    import hashlib

    from bevbuild.content import ContentHashes

    d = tmp_path / "store"
    (d / "a").mkdir(parents=True)
    (d / "a" / "chunk").write_bytes(b"12345")
    (d / "zarr.json").write_text("{}")
    hashes = ContentHashes(tmp_path / "cache.json")
    first = hashes.of(d)
    assert hashes.of(d / "a" / "chunk") == hashlib.sha256(b"12345").hexdigest()[:16]
    hashes.save()
    os.utime(d / "a" / "chunk", ns=(1, 2))  # touched: same bytes, same hash
    assert ContentHashes(tmp_path / "cache.json").of(d) == first
    (d / "a" / "chunk").write_bytes(b"12346")  # same size, other bytes
    assert ContentHashes(tmp_path / "cache.json").of(d) != first
    assert ContentHashes().of(tmp_path / "nothing") == "missing"


def test_stages_are_the_pipeline_in_order_and_bad_names_are_errors(ws, capsys):
    assert runner.STAGE_NAMES == ["world", "accumulate", "thresholds", "train", "benchmark"]
    with pytest.raises(BevbuildError, match="no stage 'nosuch'"):
        runner.run(ws, bench_recipe(), until="nosuch")
    assert main(["-w", str(ws.root), "run", "--until", "nosuch"]) == 2
    assert "no stage 'nosuch'" in capsys.readouterr().err


def test_each_stage_s_recipe_sections_are_declared_once():
    """The stamps, the split keys and the `recipe_hash` of thresholds.json and of a dataset
    take their sections from recipe.py's one declaration."""
    from bevbuild.accumulate import HASHED_SECTIONS as DATASET_HASHED
    from bevbuild.recipe import DATASET_SECTIONS, STAGE_SECTIONS
    from bevbuild.thresholds import HASHED_SECTIONS as THRESHOLDS_HASHED

    assert {s.name: s.sections for s in runner.STAGES} == STAGE_SECTIONS
    assert set(runner.SPLIT_SECTIONS) == set(STAGE_SECTIONS["accumulate"]) - {"splits"}
    assert THRESHOLDS_HASHED == STAGE_SECTIONS["thresholds"]
    assert DATASET_HASHED == DATASET_SECTIONS


# ---- thresholds, train and benchmark together -------------------------------------------------

LATER = ["thresholds", "train", "benchmark"]


def test_a_rerun_skips_every_stage_that_is_up_to_date(bench_trained, tmp_path):
    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")  # stamps hold relative paths
    assert _statuses(runner.run(ws, recipe, only=LATER, progress=False)) == dict.fromkeys(
        LATER, "skipped"
    )
    # A benchmark option reruns the benchmark only.
    more = bench_model_recipe(benchmark={"samples": 2, "figures": 0})
    assert _statuses(runner.run(ws, more, only=LATER, progress=False)) == {
        "thresholds": "skipped",
        "train": "skipped",
        "benchmark": "ran",
    }
    assert json.loads((ws.report("tiny") / "results.json").read_text())["samples"] == 2


def test_a_shipped_config_changed_in_the_code_retrains(bench_trained, tmp_path, monkeypatch):
    from bevbuild.model import config

    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    train = next(s for s in runner.STAGES if s.name == "train")
    assert runner.is_current(train, ws, recipe, runner.content_hashes(ws))
    changed = config.TINY.replace(lr=config.TINY.lr / 2)
    monkeypatch.setitem(config.CONFIGS, "tiny", changed)
    assert not runner.is_current(train, ws, recipe, runner.content_hashes(ws))


def test_an_interrupted_training_resumes_and_what_depends_on_it_reruns(
    bench_trained, tmp_path, monkeypatch
):
    from bevbuild.model import ddp

    ws, _, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    longer = bench_model_recipe(train={"steps": 7})
    real_forward, calls = ddp.Objective.forward, {"n": 0}

    def interrupt_in_step_2(self, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_forward(self, *args)

    old_step = json.loads((ws.model("tiny") / "model.json").read_text())["step"]
    monkeypatch.setattr(ddp.Objective, "forward", interrupt_in_step_2)
    with pytest.raises(KeyboardInterrupt):
        runner.run(ws, longer, only=LATER, progress=False)
    monkeypatch.undo()
    # Ctrl-C in step 2: the staged checkpoint holds the completed step, the old model is
    # untouched, and no stamp was written.
    staged = staging_dir(ws.model("tiny"))
    assert json.loads((staged / "model.json").read_text())["step"] == 1
    assert json.loads((ws.model("tiny") / "model.json").read_text())["step"] == old_step
    assert not (runner.stamps_dir(ws) / "train.json").exists()
    results = runner.run(ws, longer, only=LATER, progress=False)
    assert _statuses(results) == {"thresholds": "skipped", "train": "ran", "benchmark": "ran"}
    assert [r.resumed for r in results if r.stage == "train"] == [True]
    assert json.loads((ws.model("tiny") / "model.json").read_text())["step"] == 7
    steps = [json.loads(line)["step"] for line in (ws.model("tiny") / "log.jsonl").open()]
    assert steps == list(range(1, 8))
    assert _statuses(runner.run(ws, longer, only=LATER, progress=False)) == dict.fromkeys(
        LATER, "skipped"
    )


def test_run_command_prints_the_benchmark_table(bench_trained, tmp_path, capsys):
    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    recipe.write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml"), "run"]
    rc = main([*args, "--from", "thresholds"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "up to date, skipped" in out and "stages run: none" in out
    assert "urban: IoU (%) best of n" in out and "mIoU" in out


def test_run_builds_everything_from_a_tiny_world_then_reruns_only_what_changed(
    tmp_path, capsys, monkeypatch
):
    import tomli_w

    from bevbuild.accumulate import attributes

    recipe = tmp_path / "tiny.toml"
    recipe.write_text(tomli_w.dumps(TINY_WORLD))
    args = ["-w", str(tmp_path / "ws"), "-p", str(recipe), "run"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "stages run: world, accumulate, thresholds, train, benchmark" in out
    assert "urban: IoU (%) best of n" in out  # the table, printed at the end
    report = tmp_path / "ws" / "reports" / "tiny" / "results.json"
    first = json.loads(report.read_text())
    methods = set(first["splits"]["urban"]["methods"])
    assert {"present", "nearest", "jitter"} < methods and len(methods) == 4  # and the model
    assert main(args) == 0
    assert "stages run: none" in capsys.readouterr().out
    # New thresholds change the benchmark's input, not the model's.
    changed = {**TINY_WORLD, "thresholds": {"member_fraction": 0.4}}
    recipe.write_text(tomli_w.dumps(changed))
    assert main(args) == 0
    assert "stages run: thresholds, benchmark" in capsys.readouterr().out
    assert json.loads(report.read_text())["hashes"]["thresholds"] != first["hashes"]["thresholds"]
    # A changed sequence regenerates that sequence's log only; --force regenerates them all.
    logs = tmp_path / "ws" / "logs"

    def stamps():
        return {s: (logs / s / "points.parquet").stat().st_mtime_ns for s in ("t-a", "t-e")}

    before = stamps()
    sequences = [dict(TINY_WORLD["world"]["sequences"][0]), {**TINY_WORLD["world"]["sequences"][1]}]
    sequences[1]["frames"] = 40
    changed["world"] = {**TINY_WORLD["world"], "sequences": sequences}
    recipe.write_text(tomli_w.dumps(changed))
    assert main([*args, "--until", "world"]) == 0
    after = stamps()
    assert after["t-a"] == before["t-a"] and after["t-e"] != before["t-e"]
    assert main([*args, "--until", "world", "--force"]) == 0
    forced = stamps()
    assert forced["t-a"] != after["t-a"] and forced["t-e"] != after["t-e"]
    # Code whose datasets differ (a new DATASET_VERSION) rebuilds every split, not keeps it.
    assert main([*args, "--until", "accumulate"]) == 0  # (t-e's log changed)
    assert main([*args, "--until", "accumulate"]) == 0
    assert "stages run: none" in capsys.readouterr().out
    monkeypatch.setattr(attributes, "DATASET_VERSION", attributes.DATASET_VERSION + 1)
    assert main([*args, "--until", "accumulate"]) == 0
    out = capsys.readouterr().out
    assert "stages run: accumulate" in out and "splits built: train, urban" in out
    meta = json.loads((tmp_path / "ws" / "bev" / "urban.zarr" / "zarr.json").read_text())
    assert meta["attributes"]["dataset_version"] == attributes.DATASET_VERSION
