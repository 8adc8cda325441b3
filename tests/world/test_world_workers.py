"""generate-world's sequences on several workers: each log is byte for byte the sequence
generated alone, on a local pool and on Ray; a sequence that fails fails alone and a rerun
completes it; the bars add up."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from bevbuild.recipe import SensorConfig, SequenceSpec, parse_recipe
from bevbuild.workspace import Workspace
from bevbuild.world import generate, generate_world
from bevbuild.world.sequence import generate_sequence

SENSOR = SensorConfig(channels=16, azimuth_steps=128)
SEQUENCES = [
    ("long-town", "town", 3, 40),
    ("long-highway", "highway", 2, 36),
    ("short", "exit", 4, 9),
]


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


@pytest.mark.parametrize("workers", [2, 3])
def test_generate_world_on_a_pool_writes_the_logs_of_the_sequences_alone(whole, tmp_path, workers):
    ws = Workspace(tmp_path / "ws")
    summaries = generate_world(ws, recipe(workers), progress=False)
    for (name, *_), summary in zip(SEQUENCES, summaries, strict=True):
        assert log_bytes(ws.log(name)) == log_bytes(whole / name), name
        assert summary["frames"] == dict((n, f) for n, *_, f in SEQUENCES)[name]
    # nothing temporary is left beside the logs
    assert sorted(p.name for p in ws.logs.iterdir()) == sorted(
        [n for n, *_ in SEQUENCES] + ["recipe.toml"]
    )


def test_on_ray_the_sequences_give_the_same_logs(whole, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    from bevbuild import executor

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
    assert sorted(keys) == [0, 1, 2]  # one job a sequence


def test_a_failing_sequence_fails_alone_and_a_rerun_completes_it(whole, tmp_path, monkeypatch):
    real = generate.generate_sequence

    def failing(spec, *args, **kwargs):
        if spec.name == "long-town":
            raise ValueError("no such town")
        return real(spec, *args, **kwargs)

    monkeypatch.setattr(generate, "generate_sequence", failing)  # (in-process: one worker)
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(ValueError, match="no such town"):
        generate_world(ws, recipe(workers=1), progress=False)
    assert ws.sequences() == ["long-highway", "short"]
    assert sorted(p.name for p in ws.logs.iterdir()) == ["long-highway", "short"]
    monkeypatch.setattr(generate, "generate_sequence", real)
    summaries = generate_world(ws, recipe(), progress=False)
    assert [bool(s.get("kept")) for s in summaries] == [False, True, True]
    for name, *_ in SEQUENCES:
        assert log_bytes(ws.log(name)) == log_bytes(whole / name), name


def test_the_bars_add_up_to_each_sequence_s_frames(tmp_path, monkeypatch):
    from bevbuild import progress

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


def test_no_ray_left():
    ray = sys.modules.get("ray")
    assert ray is None or not ray.is_initialized()
