"""generate-world and accumulate at scale: a local Ray of 2 CPUs gives the logs and
datasets of a local run, byte for byte and array for array; a run that fails or is cut off
leaves no corrupt dataset, and a rerun does only the sequences that are missing."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from bevbuild.accumulate import accumulate, accumulate_hash, work
from bevbuild.cli import main
from bevbuild.dataset import open_dataset
from bevbuild.recipe import parse_recipe
from bevbuild.runner import KEY_ATTR
from bevbuild.workspace import Workspace
from bevbuild.world import generate, generate_world
from bevbuild.world.sequence import FIGURE_NAME

SEQUENCES = [("ray-a", "town", 1, 24), ("ray-b", "highway", 2, 16), ("ray-c", "town", 3, 24)]
SPLITS = {"train": ["ray-a", "ray-b"], "eval": ["ray-c"]}
RECIPE = {
    "name": "scale-ray",
    "seed": 5,
    "taxonomy": "carla",
    "splits": SPLITS,
    "world": {
        "sensor": {"channels": 8, "azimuth_steps": 256, "max_range_m": 40.0},
        "sequences": [
            {"name": n, "scenario": sc, "seed": seed, "frames": f} for n, sc, seed, f in SEQUENCES
        ],
    },
    # gt poses keep this test about the executor; KISS-ICP's own byte-equality across runs
    # (one registration thread per sequence) is tests/test_odometry.py's
    "accumulate": {
        "poses": "gt",
        "grid_size": 16,
        "resolution_m": 1.0,
        "past_horizon_m": 4.0,
        "future_horizon_m": 8.0,
        "spacing_m": 4.0,
        "augment": {"copies": 1},
    },
}
NAMES = [n for n, *_ in SEQUENCES]


def recipe():
    return parse_recipe(RECIPE, "scale-ray")


def write_recipe(directory: Path) -> Path:
    path = directory / "scale-ray.toml"
    path.write_text(tomli_w.dumps(RECIPE))
    return path


@pytest.fixture(autouse=True)
def no_ray_left():
    """Every stage shuts down the Ray it started: one left running fails the test, and is
    shut down here so that it does not leak into other tests."""
    yield
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
        pytest.fail("a stage left Ray running")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The tiny recipe built locally with a pool of 2 workers: logs and datasets."""
    root = tmp_path_factory.mktemp("scale-local")
    ws = Workspace(root)
    generate_world(ws, recipe(), workers=2, progress=False)
    accumulate(ws, recipe(), workers=2, progress=False)
    return root


def log_files(root: Path, name: str) -> dict[str, bytes]:
    folder = Workspace(root).log(name)
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def assert_same_datasets(a_root: Path, b_root: Path) -> None:
    """Every array of every split equal, and every attribute."""
    for split in SPLITS:
        a = open_dataset(Workspace(a_root).dataset(split))
        b = open_dataset(Workspace(b_root).dataset(split))
        names = sorted(name for name, _ in a.group.arrays())
        assert names == sorted(name for name, _ in b.group.arrays())
        assert "present" in names and len(a) > 0
        for name in names:
            np.testing.assert_array_equal(a.group[name][...], b.group[name][...], err_msg=name)
        # the runner's key is recorded by the command after the stage (not by the library call)
        assert _without(a.attrs, KEY_ATTR) == _without(b.attrs, KEY_ATTR)


def _without(attrs, key: str) -> dict:
    return {k: v for k, v in dict(attrs).items() if k != key}


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# ---- Ray against local ---------------------------------------------------------------------


def test_ray_gives_the_logs_and_datasets_of_a_local_run(reference, tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")
    from bevbuild import executor

    on_ray: list[list] = []  # the keys of the jobs each queue ran on Ray
    real_queue = executor.TaskQueue._ray

    def queue_spy(self):
        on_ray.append([])
        for key, result in real_queue(self):
            on_ray[-1].append(key)
            yield key, result

    monkeypatch.setattr(executor.TaskQueue, "_ray", queue_spy)
    path = write_recipe(tmp_path)
    ws = tmp_path / "ws"
    common = ["-w", str(ws), "-p", str(path)]
    args = ["generate-world", "--executor", "ray", "--workers", "2", "-q"]
    assert main([*common, *args]) == 0
    assert not ray.is_initialized()  # the stage shut down the Ray it started
    for name in NAMES:
        assert log_files(ws, name) == log_files(reference, name)
    assert main([*common, "accumulate", "--executor", "ray", "--workers", "2"]) == 0
    assert "samples in 2 split(s)" in capsys.readouterr().out
    assert_same_datasets(reference, ws)
    assert not (ws / "bev" / ".partial").exists()
    world, stage = on_ray
    assert len(world) == 3  # generate-world: a task per sequence
    # accumulate: a task per sequence for each phase (these are too short to be cut)
    assert sorted(key[0] for key in stage) == ["accumulate"] * 3 + ["odometry"] * 3
    # a recipe that asks for Ray is the same recipe to `bevbuild run`
    ray_recipe = parse_recipe(
        {
            **RECIPE,
            "world": {**RECIPE["world"], "executor": "ray", "ray_address": "10.0.0.1:6379"},
            "accumulate": {**RECIPE["accumulate"], "executor": "ray"},
        },
        "ray",
    )
    assert accumulate_hash(ray_recipe) == accumulate_hash(recipe())
    assert ray_recipe.section_hash("world") == recipe().section_hash("world")
    assert ray_recipe.dump()["world"]["executor"] == "ray"  # (still written with the recipe)


@pytest.mark.parametrize("stage", ["generate-world", "accumulate"])
def test_an_unreachable_ray_address_is_a_one_line_error(reference, tmp_path, capsys, stage):
    pytest.importorskip("ray")
    path = write_recipe(tmp_path)
    ws = tmp_path / "ws"
    if stage == "accumulate":
        ws.mkdir()
        (ws / "logs").symlink_to(reference / "logs")
    # nothing listens on port 1: --ray-address alone means --executor ray
    rc = main(["-w", str(ws), "-p", str(path), stage, "--ray-address", "127.0.0.1:1"])
    assert rc == 2
    assert "127.0.0.1:1" in one_line_error(capsys)
    assert not (ws / "bev").exists() and (stage == "accumulate" or not ws.exists())
    rc = main(["-w", str(ws), "-p", str(path), stage, "--executor", "dask"])
    assert rc == 2 and "--executor" in one_line_error(capsys)


# ---- cut off, then rerun -------------------------------------------------------------------


def test_a_failed_sequence_is_all_a_rerun_of_generate_world_does(reference, tmp_path, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    real = generate.generate_sequence
    calls: list[str] = []
    fail = {"ray-b"}

    def counting(spec, *args, **kwargs):
        calls.append(spec.name)
        if spec.name in fail:
            raise RuntimeError("worker lost")
        return real(spec, *args, **kwargs)

    monkeypatch.setattr(generate, "generate_sequence", counting)
    with pytest.raises(RuntimeError, match="worker lost"):
        generate_world(ws, recipe(), workers=1, progress=False)
    assert calls == NAMES  # the failure did not stop the sequence after it
    assert ws.sequences() == ["ray-a", "ray-c"]
    assert sorted(p.name for p in ws.logs.iterdir()) == ["ray-a", "ray-c"]  # nothing partial
    before = {n: (ws.log(n) / "points.parquet").stat().st_mtime_ns for n in ("ray-a", "ray-c")}

    calls.clear()
    fail.clear()
    summaries = generate_world(ws, recipe(), workers=1, progress=False)
    assert calls == ["ray-b"]
    assert [bool(s.get("kept")) for s in summaries] == [True, False, True]
    for name in ("ray-a", "ray-c"):  # kept, not rewritten
        assert (ws.log(name) / "points.parquet").stat().st_mtime_ns == before[name]
    for name in NAMES:
        assert log_files(ws.root, name) == log_files(reference, name)

    # with force a complete log is generated again; a log without its map (cut off after
    # the log was renamed into place) is not complete
    calls.clear()
    generate_world(ws, recipe(), sequences=["ray-b"], force=True, progress=False)
    assert calls == ["ray-b"]
    (ws.log("ray-c") / FIGURE_NAME).unlink()
    calls.clear()
    generate_world(ws, recipe(), progress=False)
    assert calls == ["ray-c"]
    assert log_files(ws.root, "ray-c") == log_files(reference, "ray-c")


def test_an_interrupted_accumulate_keeps_what_it_finished(reference, tmp_path, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    ws.logs.symlink_to(reference / "logs")
    partial = ws.bev / ".partial"
    real_odometry, real_accumulate = work.odometry_task, work.accumulate_task
    calls: dict[str, list[str]] = {"odometry": [], "accumulate": []}

    def odometry(job, report=None):
        calls["odometry"].append(job.name)
        if fail.get("odometry") == job.name:
            raise RuntimeError("odometry failed")
        return real_odometry(job, report)

    def accumulate_one(job, report=None):
        calls["accumulate"].append(job.name)
        if fail.get("accumulate") == job.name:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the run
        return real_accumulate(job, report)

    monkeypatch.setattr(work, "odometry_task", odometry)
    monkeypatch.setattr(work, "accumulate_task", accumulate_one)

    # 1. the odometry of one sequence fails (odometry runs longest first): the others' is
    # kept, the split that does not wait for it is accumulated meanwhile, none is published
    fail = {"odometry": "ray-c"}
    with pytest.raises(RuntimeError, match="odometry failed"):
        accumulate(ws, recipe(), progress=False)
    assert calls == {"odometry": ["ray-a", "ray-c", "ray-b"], "accumulate": ["ray-a", "ray-b"]}
    assert sorted(p.name for p in (partial / "odometry").iterdir()) == ["ray-a.npz", "ray-b.npz"]
    assert not ws.dataset("train").exists() and not ws.dataset("eval").exists()

    # 2. interrupted while accumulating the last sequence
    calls = {"odometry": [], "accumulate": []}
    fail = {"accumulate": "ray-c"}
    with pytest.raises(KeyboardInterrupt):
        accumulate(ws, recipe(), progress=False)
    assert calls == {"odometry": ["ray-c"], "accumulate": ["ray-c"]}
    assert sorted(p.name for p in ws.bev.iterdir()) == [".partial"]  # no split published

    # 3. the rerun does the rest only, and ends with the datasets of an uninterrupted run
    calls = {"odometry": [], "accumulate": []}
    fail = {}
    result = accumulate(ws, recipe(), progress=False)
    assert calls == {"odometry": [], "accumulate": ["ray-c"]}
    assert result["resumed"] == {"odometry": NAMES, "accumulate": ["ray-a", "ray-b"]}
    assert set(result["sequences"]) == set(NAMES)
    assert_same_datasets(reference, ws.root)
    assert not partial.exists()  # nothing kept once the splits are complete

    # 4. what an interrupted run of another recipe left is not reused where it differs
    calls = {"odometry": [], "accumulate": []}
    fail = {"accumulate": "ray-b"}
    other = dict(RECIPE, seed=6)  # other augmentations
    with pytest.raises(KeyboardInterrupt):
        accumulate(ws, parse_recipe(other, "other"), progress=False)
    calls = {"odometry": [], "accumulate": []}
    fail = {}
    accumulate(ws, recipe(), progress=False)
    # the seed is in both phases' jobs, but an evaluation split has no augmentation: the rows
    # of ray-c, which the other recipe's run finished, are the same rows and are kept
    assert {k: sorted(v) for k, v in calls.items()} == {
        "odometry": NAMES,
        "accumulate": ["ray-a", "ray-b"],
    }
    assert_same_datasets(reference, ws.root)


def test_sequences_cut_into_parts_give_the_same_datasets_and_resume_by_part(
    reference, tmp_path, monkeypatch
):
    """A sequence accumulated as runs of its samples writes the rows of one uncut job; an
    interrupt keeps the parts that were written, and the rerun does the rest only."""
    from bevbuild.accumulate import samples

    monkeypatch.setattr(samples, "PART_FRAMES", 6)  # 16-24 frames: 2-4 parts each
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    ws.logs.symlink_to(reference / "logs")
    real_accumulate = work.accumulate_task
    parts: list[tuple[str, int]] = []

    def accumulate_one(job, report=None):
        parts.append((job.name, int(job.offset)))
        if len(parts) == stop_at:
            raise KeyboardInterrupt
        return real_accumulate(job, report)

    monkeypatch.setattr(work, "accumulate_task", accumulate_one)
    stop_at = 4
    with pytest.raises(KeyboardInterrupt):
        accumulate(ws, recipe(), progress=False)
    first = list(parts)
    assert len({name for name, _ in first}) < len(first)  # some sequence came in parts
    parts.clear()
    stop_at = 0
    accumulate(ws, recipe(), progress=False)
    assert parts[0] == first[-1] and not set(parts) & set(first[:-1])  # the rest only
    assert_same_datasets(reference, ws.root)
    rows = sorted(first[:-1] + parts)
    assert len(rows) == len(set(rows)) > len(NAMES)
