"""Logs that `bevbuild validate` rejects are rejected by `accumulate` too, with the same check's
one line (exit 2, no traceback, no dataset); the SemanticKITTI importer rejects non-rigid
poses; meta.json of the wrong shape is a line of validate, not a crash of accumulate."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest
from fixtures.importing import make_kitti_layout
from fixtures.inputs import (
    inputs_rewrite_frames,
    inputs_rewrite_points,
    inputs_set_column,
    inputs_workspace,
)

from bevbuild.cli import main
from bevbuild.logs import LogReader, validate_log


def _points_value(column: str, frame: int, value):
    def change(t):
        v = t.column(column).to_numpy().copy()
        rows = np.flatnonzero(t.column("frame").to_numpy() == frame)
        v[rows[len(rows) // 2]] = value
        return inputs_set_column(t, column, v)

    return lambda log: inputs_rewrite_points(log, change)


def _frames_value(column: str, index: int, value):
    def change(t):
        v = t.column(column).to_pylist()
        v[index] = value(v[index]) if callable(value) else value
        return inputs_set_column(t, column, v)

    return lambda log: inputs_rewrite_frames(log, change)


def _label_type(log):
    # a label column of int32 where the format says uint16
    def change(t):
        return inputs_set_column(t, "label", t.column("label").to_numpy(), pa.int32())

    inputs_rewrite_points(log, change)


def _points_out_of_order(log):
    # the row groups of frames 1 and 2 swapped: points no longer sorted by frame
    import pyarrow.parquet as pq

    table = pq.read_table(log / "points.parquet")
    frames = table.column("frame").to_numpy()
    order = [0, 2, 1, *range(3, int(frames.max()) + 1)]
    with pq.ParquetWriter(log / "points.parquet", table.schema) as writer:
        for f in order:
            writer.write_table(table.filter(pa.compute.equal(table.column("frame"), f)))


def _meta(key, value):
    def change(log):
        meta = json.loads((log / "meta.json").read_text())
        meta[key] = value
        (log / "meta.json").write_text(json.dumps(meta))

    return change


def _shear(pose):
    m = np.asarray(pose).reshape(4, 4).copy()
    m[0, 1] += 0.2  # a shear: not a rotation
    return m.reshape(-1).tolist()


# (damage, the file the line names, what it says): each exits 0 from accumulate before
BAD_LOGS = {
    "NaN coordinate": (_points_value("x", 2, np.nan), "points.parquet", "non-finite x"),
    "inf coordinate": (_points_value("z", 1, np.inf), "points.parquet", "non-finite z"),
    "NaN point time": (_points_value("t", 0, np.nan), "points.parquet", "non-finite t"),
    "label outside the taxonomy": (
        _points_value("label", 5, 999),
        "points.parquet",
        "label 999 not in the taxonomy",
    ),
    "frames out of order": (
        _frames_value("frame", 3, 1),
        "frames.parquet",
        "frames not sorted and unique: frame 1 after 2",
    ),
    "duplicated frame": (
        _frames_value("frame", 3, 2),
        "frames.parquet",
        "frames not sorted and unique: frame 2 after 2",
    ),
    "points out of order": (
        _points_out_of_order,
        "points.parquet",
        "points not sorted by frame: frame 1 after 2",
    ),
    "non-rigid pose": (
        _frames_value("pose", 4, _shear),
        "frames.parquet",
        "frame 4: pose rotation is not orthonormal",
    ),
    "NaN timestamp": (
        _frames_value("timestamp", 6, np.nan),
        "frames.parquet",
        "non-finite timestamp",
    ),
    "wrong column type": (_label_type, "points.parquet", "label: int32"),
    "sensor is a string": (_meta("sensor", "lidar"), "meta.json", "key 'sensor' is str"),
    "mount height not a number": (
        _meta("sensor", {"mount_height_m": "high"}),
        "meta.json",
        "key 'sensor.mount_height_m' is 'high'",
    ),
}


@pytest.mark.parametrize("name", list(BAD_LOGS))
def test_accumulate_rejects_what_validate_rejects(inputs_log, tmp_path, capsys, name):
    damage, culprit, message = BAD_LOGS[name]
    ws, log, recipe = inputs_workspace(tmp_path, inputs_log)
    damage(log)

    assert main(["validate", str(log)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    found = [ln for ln in err.splitlines() if message in ln]
    assert found and found[0].startswith(str(log / culprit)), err

    rc = main(["-w", str(ws), "-p", str(recipe), "accumulate"])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2, captured.out
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert lines[0].startswith(f"error: {log / culprit}: ") and message in lines[0], lines
    assert not (ws / "bev" / "eval.zarr").exists()


def test_the_valid_copy_accumulates(inputs_log, tmp_path, capsys):
    # the damage, not the fixture, is what the tests above reject
    ws, log, recipe = inputs_workspace(tmp_path, inputs_log)
    assert validate_log(log) == []
    assert main(["-w", str(ws), "-p", str(recipe), "accumulate"]) == 0
    assert (ws / "bev" / "eval.zarr").is_dir()


def test_reader_checks_are_validates_checks(inputs_log, tmp_path):
    # LogReader (what every stage opens) raises validate's first line for the frame table
    from bevbuild.errors import BevbuildError

    _, log, _ = inputs_workspace(tmp_path, inputs_log)
    _frames_value("pose", 2, _shear)(log)
    first = validate_log(log)[0]
    with pytest.raises(BevbuildError) as exc:
        LogReader(log)
    assert str(exc.value) == first


def test_schema_message_is_one_line_without_escapes(inputs_log, tmp_path):
    _, log, _ = inputs_workspace(tmp_path, inputs_log)
    _label_type(log)
    (line,) = validate_log(log)
    assert "\\n" not in line and "\n" not in line
    assert "label: int32" in line and "label: uint16" in line


def test_semantickitti_import_rejects_a_non_rigid_pose(tmp_path, capsys):
    lidar = np.tile(np.eye(4), (3, 1, 1))
    lidar[:, 0, 3] = np.arange(3.0)
    seq = make_kitti_layout(tmp_path / "src" / "05", frames=3, points=200, lidar_poses=lidar)
    rows = np.loadtxt(seq["root"] / "poses.txt")
    rows[1, :3] *= 1.5  # the first row of frame 1's rotation scaled: not orthonormal
    np.savetxt(seq["root"] / "poses.txt", rows, "%.12e")
    ws = tmp_path / "ws"
    rc = main(["-w", str(ws), "import-logs", str(seq["root"]), "--format", "semantickitti", "-q"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"error: {seq['root'] / 'poses.txt'}: line 2: pose rotation")
    assert not (ws / "logs").exists() or not any((ws / "logs").iterdir())
