"""`bevbuild view --save`: recordings of a log and of a dataset that rerun's own reader reads
back with the points, poses, trajectories, class images and legend they were made from."""

from __future__ import annotations

import numpy as np
import pytest

rerun = pytest.importorskip("rerun")

from fixtures.accumulate import acc_make_log  # noqa: E402
from fixtures.model import model_scene_counts, model_table, model_write_dataset  # noqa: E402

from bevbuild.cli import main  # noqa: E402
from bevbuild.logs import LogReader  # noqa: E402


def _entities(path) -> dict[str, list]:
    """entity path -> the record batches of its chunks, read with rerun's RrdReader."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _rows(batches, column: str) -> list:
    return [
        row for b in batches if column in b.schema.names for row in b.column(column).to_pylist()
    ]


def test_a_log_recording_holds_its_sweeps_poses_and_both_trajectories(tmp_path, capsys):
    log_path = tmp_path / "logs" / "curvy"
    acc_make_log(log_path, sequence="curvy", frames=24, seed=2)
    log = LogReader(log_path)
    out = tmp_path / "curvy.rrd"
    rc = main(
        ["-w", str(tmp_path), "view", str(log_path), "--poses", "kiss-icp", "--save", str(out)]
    )
    assert rc == 0, capsys.readouterr().err
    assert f"{out}: 24 sweeps of curvy" in capsys.readouterr().out

    entities = _entities(out)
    points = entities["/world/sensor/points"]
    assert _rows(points, "frame") == log.frame_ids.tolist()
    for k in (0, 17):
        frame = log[k]
        xyz = np.array(_rows(points, "Points3D:positions")[k], np.float32)
        np.testing.assert_array_equal(xyz, frame.xyz)
        np.testing.assert_array_equal(_rows(points, "Points3D:class_ids")[k], frame.label)
    sensor = entities["/world/sensor"]
    translations = np.array(_rows(sensor, "Transform3D:translation")).reshape(-1, 3)
    np.testing.assert_allclose(translations, log.poses[:, :3, 3], atol=1e-4)
    truth = np.array(_rows(entities["/world/trajectory/ground_truth"], "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(truth, log.poses[:, :3, 3], atol=1e-4)
    estimate = np.array(_rows(entities["/world/trajectory/estimated"], "LineStrips3D:strips")[0][0])
    assert estimate.shape == truth.shape
    assert np.abs(estimate - truth).max() < 0.5  # KISS-ICP tracks the ray-cast street
    legend = str(_rows(entities["/world"], "AnnotationContext:context"))
    assert "road" in legend and "unobserved" in legend


def test_a_dataset_recording_holds_x_x_star_and_draws_as_class_images(tmp_path, capsys):
    present, future = model_scene_counts(3, 16, seed=1)
    path = model_write_dataset(tmp_path / "bev" / "val.zarr", present, future, model_table())
    out = tmp_path / "val.rrd"
    args = ["-w", str(tmp_path), "view", str(path), "--save", str(out), "--samples", "0,2"]
    rc = main([*args, "--predictor", "nearest", "-n", "2"])
    assert rc == 0, capsys.readouterr().err

    entities = _entities(out)
    for name, maps in (("/bev/x", present), ("/bev/x_star", future)):
        images = entities[name]
        assert _rows(images, "sample") == [0, 2]
        for row, i in enumerate((0, 2)):
            # CARLA ids are the rows of the counts; 29 is `unobserved`
            expected = np.where(maps[i].sum(-1) > 0, maps[i].argmax(-1), 29).astype(np.uint16)
            got = np.array(_rows(images, "SegmentationImage:buffer")[row], np.uint8)
            np.testing.assert_array_equal(got.view(np.uint16).reshape(16, 16), expected)
    for k in (0, 1):
        draws = entities[f"/bev/draws/{k}"]
        assert _rows(draws, "sample") == [0, 2]
        got = np.array(_rows(draws, "SegmentationImage:buffer")[0], np.uint8).view(np.uint16)
        assert (got != 29).all()  # `nearest` fills every cell


def test_view_of_something_else_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc = main(
        ["-w", str(tmp_path), "view", str(tmp_path / "empty"), "--save", str(tmp_path / "x.rrd")]
    )
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: ")


def test_a_report_recording_holds_the_samples_it_scored_with_its_predictors_draws(tmp_path, capsys):
    from fixtures.bench import bench_make_workspace, bench_recipe

    from bevbuild.benchmark import benchmark
    from bevbuild.dataset import open_dataset
    from bevbuild.thresholds import fit_thresholds

    ws = bench_make_workspace(tmp_path / "ws", train=6, evaluation=3, grid=16)
    recipe = bench_recipe(benchmark={"samples": 2, "figures": 0})
    fit_thresholds(ws, recipe, progress=False)
    benchmark(ws, recipe, predictor="jitter", progress=False)
    out = tmp_path / "report.rrd"
    rc = main(["view", str(ws.report("jitter")), "--save", str(out)])
    assert rc == 0, capsys.readouterr().err

    entities = _entities(out)
    store = open_dataset(ws.dataset("urban"))
    assert _rows(entities["/bev/urban/x"], "sample") == [0, 1, 2]
    for k in (0, 1):  # as many draws as the report drew
        assert _rows(entities[f"/bev/urban/draws/{k}"], "sample") == [0, 1, 2]
    assert "/bev/urban/draws/2" not in entities
    counts = store.counts(1)[1]
    expected = np.where(counts.sum(-1) > 0, counts.argmax(-1), 29).astype(np.uint16)
    got = np.array(_rows(entities["/bev/urban/x_star"], "SegmentationImage:buffer")[1], np.uint8)
    np.testing.assert_array_equal(got.view(np.uint16).reshape(16, 16), expected)


def test_without_a_display_the_viewer_is_not_spawned_but_a_recording_can_be_saved(
    tmp_path, capsys, monkeypatch
):
    present, future = model_scene_counts(1, 8, seed=2)
    path = model_write_dataset(tmp_path / "bev" / "val.zarr", present, future, model_table())
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc = main(["-w", str(tmp_path), "view", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--save FILE.rrd" in err
    out = tmp_path / "new" / "folder" / "val.rrd"
    assert main(["-w", str(tmp_path), "view", str(path), "--save", str(out)]) == 0
    assert _rows(_entities(out)["/bev/x"], "sample") == [0]


def test_without_rerun_sdk_view_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    rc = main(["-w", str(tmp_path), "view", str(tmp_path), "--save", str(tmp_path / "x.rrd")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "bevbuild[view]" in err
