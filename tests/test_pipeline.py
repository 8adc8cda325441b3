"""`bevbuild run`: stages skipped while their recipe sections, inputs and outputs are
unchanged since their last complete run."""

from __future__ import annotations

import json
import os

import pytest
from _fixtures_bench import (
    bench_make_workspace,
    bench_recipe,
    bench_scene_counts,
    bench_write_dataset,
)

from bevbuild import pipeline
from bevbuild.cli import main
from bevbuild.errors import BevbuildError


def _statuses(results):
    return {r.stage: r.status for r in results}


def _run(ws, recipe, **kw):
    return _statuses(pipeline.run(ws, recipe, only=["thresholds"], progress=False, **kw))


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
    import bevbuild.thresholds as th

    recipe = bench_recipe(thresholds=CFG)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(th, "write_histograms", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _run(ws, recipe)
    assert not ws.thresholds.exists()
    assert not (pipeline.stamps_dir(ws) / "thresholds.json").exists()
    monkeypatch.undo()
    assert _run(ws, recipe) == {"thresholds": "ran"}
    assert _run(ws, recipe) == {"thresholds": "skipped"}


def test_fingerprint_follows_size_and_mtime_of_every_file(tmp_path):
    d = tmp_path / "store"
    (d / "a").mkdir(parents=True)
    (d / "a" / "chunk").write_bytes(b"12345")
    (d / "zarr.json").write_text("{}")
    first = pipeline.fingerprint(d)
    assert pipeline.fingerprint(d) == first
    os.utime(d / "a" / "chunk", ns=(1, 2))
    assert pipeline.fingerprint(d) != first
    assert pipeline.fingerprint(tmp_path / "nothing") == "missing"


def test_stages_are_the_pipeline_in_order_and_bad_names_are_errors(ws, capsys):
    assert pipeline.STAGE_NAMES == ["world", "accumulate", "thresholds", "train", "benchmark"]
    with pytest.raises(BevbuildError, match="no stage 'nosuch'"):
        pipeline.run(ws, bench_recipe(), until="nosuch")
    assert main(["-w", str(ws.root), "run", "--until", "nosuch"]) == 2
    assert "no stage 'nosuch'" in capsys.readouterr().err
