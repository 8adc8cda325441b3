"""`bevbuild run` says what it did: each stage's summary as its own command prints it
(thresholds fitted and skipped with the reason, the benchmark's tables), progress lines in a
log, and which recipe a first run starts and about how long it takes."""

from __future__ import annotations

import threading

import pytest
from fixtures.bench import bench_copy_workspace, bench_make_workspace, bench_recipe

from bevbuild import progress
from bevbuild.cli import main


@pytest.fixture(scope="module")
def bench_ws(tmp_path_factory):
    return bench_make_workspace(tmp_path_factory.mktemp("run-out"), train=4, evaluation=3, grid=8)


def _recipe(tmp_path, **sections):
    sections.setdefault("thresholds", {"queries": ["road", "static", "pole"]})
    sections.setdefault(
        "benchmark", {"samples": 2, "figures": 0, "predictor": "nearest", "queries": ["road"]}
    )
    return str(bench_recipe(**sections).write_resolved(tmp_path))


def test_run_prints_the_threshold_table_and_each_query_left_unfit(bench_ws, tmp_path, capsys):
    ws = bench_copy_workspace(bench_ws, tmp_path / "ws")
    bench = {"samples": 2, "figures": 0, "predictor": "nearest", "queries": ["road", "pole"]}
    recipe = _recipe(tmp_path, benchmark=bench)
    args = ["-w", str(ws.root), "-p", recipe, "run", "--from", "fit-thresholds"]
    assert main([*args, "--until", "fit-thresholds"]) == 0
    out, err = capsys.readouterr()
    assert "sufficient-similarity thresholds" in out  # fit-thresholds' own table
    assert "road" in out and "static" in out and f"wrote {ws.thresholds}" in out
    # the skipped query, with the stage's reason; and that the benchmark will need it
    assert "pole: not fit, no member cells among the observed cells of split 'train'" in out
    (line,) = [ln for ln in err.splitlines() if "'pole' not fit" in ln]
    assert "no member cells among the observed cells of split 'train'" in line
    assert "`benchmark` scores it ([benchmark] queries)" in line


def test_run_prints_the_benchmark_tables_once(bench_ws, tmp_path, capsys):
    ws = bench_copy_workspace(bench_ws, tmp_path / "ws")
    recipe = _recipe(tmp_path)
    args = ["-w", str(ws.root), "-p", recipe, "run"]
    assert main([*args, "--from", "fit-thresholds", "--until", "fit-thresholds"]) == 0
    assert "`benchmark` scores it" not in capsys.readouterr().err  # pole is not scored
    assert main([*args, "--from", "benchmark"]) == 0
    out = capsys.readouterr().out
    assert out.count("urban: IoU (%) best of n") == 1  # benchmark's summary, not twice
    assert f"wrote {ws.report('nearest')}/" in out and "report: " in out
    assert main([*args, "--from", "benchmark"]) == 0  # up to date: the table from the report
    out = capsys.readouterr().out
    assert "up to date" in out and out.count("urban: IoU (%) best of n") == 1


def test_a_first_run_of_the_default_recipe_says_what_it_runs(tmp_path, capsys):
    empty = tmp_path / "empty"
    # accumulate fails at once (no logs): what run said before it is what a first run says
    assert main(["-w", str(empty), "run", "--from", "accumulate"]) == 2
    out = capsys.readouterr().out
    assert "no --pipeline given: running the shipped recipe 'quickstart'" in out
    assert "minutes" in out and "-p tiny" in out
    for argv in (
        ["-w", str(empty), "-p", "quickstart", "run", "--from", "accumulate"],
        ["-w", str(empty), "run", "--from", "accumulate", "-p", "quickstart"],
        ["-w", str(empty), "run", "--from", "accumulate"],  # no longer empty: the lock
    ):
        assert main(argv) == 2
        assert "no --pipeline given" not in capsys.readouterr().out


def test_log_lines_report_unfinished_tasks_at_every_interval(capsys):
    lines = progress.LogLines(interval=0.01)
    seen = threading.Event()
    printed = []
    say = lines._print
    lines._print = lambda tasks, state: (say(tasks, state), printed.append((tasks, state)),
                                         seen.set())  # fmt: skip
    with lines:
        task = lines.add_task("benchmark urban", total=10)
        lines.advance(task, 3)
        assert seen.wait(10)  # a beat with no progress still prints
        tasks, state = printed[-1]
        assert tasks[0]["completed"] == 3 and state == ""
        lines.update(task, completed=10)
        seen.clear()
        assert seen.wait(10)  # every task done, the stage still working: a line still
        assert printed[-1][1] in ("done", "done; still working")
        assert seen.wait(10) and printed[-1][1] == "done; still working"
    assert any(state == "done" for _, state in printed)
    count = len(printed)
    lines._stopped.wait(0.05)
    assert len(printed) == count  # stopped: silent


def test_progress_in_a_log_is_lines(monkeypatch, capsys):
    assert isinstance(progress.bar(True), progress.LogLines)  # capsys: not a terminal
    assert progress.bar(False).disable  # rich's own disabled Progress
    with progress.LogLines(interval=60) as lines:
        task = lines.add_task("thresholds on train", total=4)
        for _ in range(4):
            lines.advance(task)
    out = capsys.readouterr().out.splitlines()
    assert out == ["[0:00:00] thresholds on train: 4/4 (100 %) done"]


def test_a_stage_heartbeat_speaks_only_when_its_bars_are_quiet(capsys):
    assert isinstance(progress.heartbeat("benchmark"), progress.LogLines)  # not a terminal
    assert progress.heartbeat("benchmark", enabled=False).disable
    beat = progress.LogLines(interval=0.05, label="benchmark")
    bar = progress.LogLines(interval=60)
    task = bar.add_task("scoring", total=1)
    active = progress._ACTIVE[0]
    bar.start()
    assert progress._ACTIVE[0] == active + 1  # a bar up: the heartbeat leaves it the beat
    bar.advance(task)  # a bar's line ...
    bar.stop()
    assert progress._ACTIVE[0] == active
    assert beat._since() == progress._LAST_LINE[0] > 0  # ... counts as the heartbeat's
    own = progress.LogLines(interval=0.05)
    assert own._since() == own._last  # a bar counts only its own lines
    with beat:  # nothing else prints: the heartbeat does
        while "benchmark: working" not in capsys.readouterr().out:
            beat._stopped.wait(0.05)
