"""generate-world's long sequences in parts (bevbuild/world/parts.py, staging.py): a sequence
generated as parts is byte for byte the sequence generated whole, on a local pool and on Ray;
a part that fails fails its sequence only and leaves nothing staged; the bars add up; and the
plan cuts only where the run is shorter for it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from bevbuild.recipe import SensorConfig, SequenceSpec, parse_recipe
from bevbuild.workspace import Workspace
from bevbuild.world import generate_world, parts
from bevbuild.world.sequence import generate_part, generate_sequence

SENSOR = SensorConfig(channels=16, azimuth_steps=128)
FILES = ["frames.parquet", "meta.json", "points.parquet", "topdown.png"]
SEQUENCES = [
    ("long-town", "town", 3, 40),
    ("long-highway", "highway", 2, 36),
    ("short", "exit", 4, 9),
]
CUTS = {"long-town": (13, 27), "long-highway": (20,)}  # frames where the parts start


def log_bytes(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def recipe(workers: int = 2):
    return parse_recipe(
        {
            "name": "parts",
            "world": {
                "workers": workers,
                "sensor": SENSOR.model_dump(mode="json"),
                "sequences": [
                    {"name": n, "scenario": sc, "seed": seed, "frames": f}
                    for n, sc, seed, f in SEQUENCES
                ],
            },
        },
        "parts",
    )


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """The sequences generated whole, one after the other (`generate_sequence` alone)."""
    root = tmp_path_factory.mktemp("whole")
    for name, scenario, seed, frames in SEQUENCES:
        spec = SequenceSpec(name=name, scenario=scenario, seed=seed, frames=frames)
        generate_sequence(spec, SENSOR, root / name, cast_ahead=False)
    return root


def forced_plan(frames, workers, wait=True):
    """The test's cuts, whatever the cost model would choose."""
    by_frames = {f: CUTS.get(n, ()) for n, _, _, f in SEQUENCES}
    return [parts.Plan(f, by_frames[f]) for f in frames]


def test_parts_appended_by_the_writing_job_give_the_bytes_of_the_whole(whole, tmp_path):
    name, scenario, seed, frames = SEQUENCES[0]
    spec = SequenceSpec(name=name, scenario=scenario, seed=seed, frames=frames)
    staging = tmp_path / "staging"
    # the later part first: nothing it does depends on the frames before it but the seed
    generate_part(spec, SENSOR, staging / "b", 27, 40, cast_ahead=False)
    generate_part(spec, SENSOR, staging / "a", 13, 27, cast_ahead=True)
    summary = generate_sequence(
        spec, SENSOR, tmp_path / name, stop=13, staged=[staging / "a", staging / "b"]
    )
    assert sorted(log_bytes(tmp_path / name)) == FILES
    assert log_bytes(tmp_path / name) == log_bytes(whole / name)
    assert summary["frames"] == 40 and summary["points"] > 0
    # parts that do not follow on are refused, not written
    with pytest.raises(ValueError, match="starts at 27, not 13"):
        generate_sequence(spec, SENSOR, tmp_path / "gap", stop=13, staged=[staging / "b"])
    assert not (tmp_path / "gap").exists()


@pytest.mark.parametrize("workers", [2, 3])
def test_generate_world_in_parts_writes_the_logs_of_the_sequences_whole(
    whole, tmp_path, monkeypatch, workers
):
    monkeypatch.setattr(parts, "plan_parts", forced_plan)
    ws = Workspace(tmp_path / "ws")
    summaries = generate_world(ws, recipe(workers), progress=False)
    for (name, *_), summary in zip(SEQUENCES, summaries, strict=True):
        assert log_bytes(ws.log(name)) == log_bytes(whole / name), name
        assert summary["frames"] == dict((n, f) for n, *_, f in SEQUENCES)[name]
    # nothing staged is left beside the logs
    assert sorted(p.name for p in ws.logs.iterdir()) == sorted(
        [n for n, *_ in SEQUENCES] + ["recipe.toml"]
    )


def test_on_ray_the_parts_give_the_same_logs(whole, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    from bevbuild import executor

    monkeypatch.setattr(parts, "plan_parts", forced_plan)
    keys: list = []
    real_queue = executor.TaskQueue._ray

    def queue_spy(self):
        for key, result in real_queue(self):
            keys.append(key)
            yield key, result

    monkeypatch.setattr(executor.TaskQueue, "_ray", queue_spy)
    ws = Workspace(tmp_path / "ws")
    try:
        generate_world(ws, recipe(), executor="ray", progress=False)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    for name, *_ in SEQUENCES:
        assert log_bytes(ws.log(name)) == log_bytes(whole / name), name
    # three parts and three logs, each log's job after its parts
    assert sorted(k for k in keys if k[0] == "part") == [
        ("part", 0, 13),
        ("part", 0, 27),
        ("part", 1, 20),
    ]
    for k in (0, 1):
        assert keys.index(("sequence", k)) > max(
            i for i, key in enumerate(keys) if key[:2] == ("part", k)
        )


def test_a_failing_part_fails_its_sequence_only_and_a_rerun_completes_it(
    whole, tmp_path, monkeypatch
):
    def bad_plan(frames, workers, wait=True):
        plans = forced_plan(frames, workers, wait)
        return [parts.Plan(p.frames, (p.cuts[0], 99)) if p.frames == 40 else p for p in plans]

    monkeypatch.setattr(parts, "plan_parts", bad_plan)  # a part of frames 99..39: it fails
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(ValueError, match="a part is frames"):
        generate_world(ws, recipe(), progress=False)
    assert ws.sequences() == ["long-highway", "short"]
    assert sorted(p.name for p in ws.logs.iterdir()) == ["long-highway", "short"]  # no staging
    monkeypatch.setattr(parts, "plan_parts", forced_plan)
    summaries = generate_world(ws, recipe(), progress=False)
    assert [bool(s.get("kept")) for s in summaries] == [False, True, True]
    for name, *_ in SEQUENCES:
        assert log_bytes(ws.log(name)) == log_bytes(whole / name), name


def test_the_bars_add_up_to_each_sequence_s_frames(tmp_path, monkeypatch):
    from bevbuild import progress

    monkeypatch.setattr(parts, "plan_parts", forced_plan)
    seen: dict[int, list[int]] = {}
    totals: dict[int, int] = {}

    class Bar:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def add_task(self, description, total):
            totals[len(totals)] = total
            seen[len(seen)] = []
            return len(totals) - 1

        def update(self, task, completed):
            seen[task].append(completed)

    monkeypatch.setattr(progress, "bar", lambda enabled: Bar())
    generate_world(Workspace(tmp_path / "ws"), recipe(), progress=True)
    for task, values in seen.items():
        assert values and values[-1] == totals[task]
        assert max(values) <= totals[task]
        assert values == sorted(values)


def test_the_plan_cuts_a_long_sequence_only_where_the_run_is_shorter():
    paper = [2100, 2100, 2100, 700, 200]
    plans = parts.plan_parts(paper, 2)
    cut = [p for p in plans if p.cuts]
    assert len(cut) == 1 and cut[0].frames == 2100
    assert parts.simulate(plans, 2) < 0.95 * parts.simulate([parts.Plan(f) for f in paper], 2)
    # each part's frames are its own, all of them once
    for p in plans:
        ranges = [(0, p.stop), *p.parts]
        assert [a for a, _ in ranges[1:]] == [b for _, b in ranges[:-1]] and ranges[-1][
            1
        ] == p.frames
    # one worker, or sequences as even as the quickstart's, or too short: whole
    assert all(not p.cuts for p in parts.plan_parts(paper, 1))
    quickstart = [400, 400, 400, 400, 250, 250, 300, 300]
    assert all(not p.cuts for p in parts.plan_parts(quickstart, 2))
    assert all(not p.cuts for p in parts.plan_parts([24, 16, 24], 2))
    # one long sequence on two workers: cut in two, run side by side
    (alone,) = parts.plan_parts([3000], 2)
    assert len(alone.cuts) == 1 and parts.simulate([alone], 2) < 0.7 * 3060
    # on Ray a sequence's log is written once its parts are done: two parts side by side,
    # then the log's frames
    (on_ray,) = parts.plan_parts([3000], 2, wait=False)
    assert len(on_ray.cuts) == 2
    assert parts.simulate([on_ray], 2, wait=False) > parts.simulate([alone], 2)


def test_no_ray_left():
    ray = sys.modules.get("ray")
    assert ray is None or not ray.is_initialized()
