"""The sensor-log format: round trip, streaming layout, and `bevbuild validate` on corruptions."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bevbuild.cli import main
from bevbuild.logs import LogReader, LogWriter, validate_log


def _pose(yaw: float, x: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [x, 2.0 * x, 0.1]
    return m


def write_log(path, n_frames=5, seed=0, empty_frame=None, embedding_dim=None):
    rng = np.random.default_rng(seed)
    frames = []
    with LogWriter(
        path,
        sequence=path.name,
        source="procedural",
        taxonomy="carla",
        sensor={"channels": 4},
        seed=seed,
        embedding_dim=embedding_dim,
    ) as w:
        for f in range(n_frames):
            n = 0 if f == empty_frame else int(rng.integers(50, 200))
            fr = {
                "frame": f * 2,
                "timestamp": 0.1 * f,
                "pose": _pose(0.1 * f, f),
                "xyz": rng.normal(size=(n, 3)).astype(np.float32),
                "t": rng.uniform(0, 0.1, n).astype(np.float32),
                "instance": rng.integers(0, 9, n).astype(np.uint32),
            }
            if embedding_dim is None:
                fr["label"] = rng.integers(0, 29, n).astype(np.uint16)
            else:
                fr["embedding"] = rng.normal(size=(n, embedding_dim)).astype(np.float16)
            w.write_frame(**fr)
            frames.append(fr)
    return frames


@pytest.fixture
def log(tmp_path):
    path = tmp_path / "seq"
    return path, write_log(path, empty_frame=3)


def test_round_trip_is_identical(log):
    path, frames = log
    r = LogReader(path)
    assert len(r) == len(frames)
    for fr, got in zip(frames, r, strict=True):
        assert got.frame == fr["frame"]
        assert got.timestamp == fr["timestamp"]
        np.testing.assert_array_equal(got.pose, fr["pose"])
        for key in ("xyz", "t", "instance", "label"):
            np.testing.assert_array_equal(getattr(got, key), fr[key])
            assert getattr(got, key).dtype == fr[key].dtype
    assert validate_log(path) == []


def test_open_vocabulary_round_trip(tmp_path):
    path = tmp_path / "ov"
    frames = write_log(path, n_frames=3, embedding_dim=8)
    r = LogReader(path)
    np.testing.assert_array_equal(r[1].embedding, frames[1]["embedding"])
    assert r[1].label is None and r.embedding_dim == 8
    assert validate_log(path) == []


def test_layout_is_columnar_with_a_row_group_per_frame(log):
    path, frames = log
    pf = pq.ParquetFile(path / "points.parquet")
    assert pf.metadata.num_row_groups == len(frames) - 1  # the empty frame has none
    assert pf.schema_arrow.field("label").type == pa.uint16()
    table = pq.read_table(path / "frames.parquet")
    assert table.column("n_points").to_pylist() == [len(f["xyz"]) for f in frames]
    meta = json.loads((path / "meta.json").read_text())
    assert meta["format"] == "bevbuild-log/1" and meta["n_frames"] == len(frames)


def test_failed_write_leaves_nothing(tmp_path):
    path = tmp_path / "seq"
    with (
        pytest.raises(RuntimeError),
        LogWriter(path, sequence="s", source="procedural", taxonomy="carla", sensor={}),
    ):
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def _rewrite(path, name, fn):
    table = pq.read_table(path / name)
    pq.write_table(fn(table), path / name)


def _set_column(table, name, values):
    i = table.schema.get_field_index(name)
    return table.set_column(
        i, table.schema.field(name), pa.array(values, table.schema.field(name).type)
    )


def _nan_coordinate(p):
    t = pq.read_table(p / "points.parquet")
    x = t.column("x").to_numpy().copy()
    x[7] = np.nan
    # keep one row group per frame
    rows = t.column("frame").to_numpy()
    t = _set_column(t, "x", x)
    w = pq.ParquetWriter(p / "points.parquet", t.schema)
    for f in np.unique(rows):
        w.write_table(t.filter(pa.compute.equal(t.column("frame"), f)))
    w.close()


def _unknown_label(p):
    t = pq.read_table(p / "points.parquet")
    lab = t.column("label").to_numpy().copy()
    lab[:] = 999
    t = _set_column(t, "label", lab)
    rows = t.column("frame").to_numpy()
    w = pq.ParquetWriter(p / "points.parquet", t.schema)
    for f in np.unique(rows):
        w.write_table(t.filter(pa.compute.equal(t.column("frame"), f)))
    w.close()


def _bad_pose(p):
    def fn(t):
        poses = t.column("pose").to_pylist()
        poses[1] = (np.array(poses[1]) * np.r_[[2.0] * 12, [1.0] * 4]).tolist()
        return _set_column(t, "pose", poses)

    _rewrite(p, "frames.parquet", fn)


def _unsorted(p):
    def fn(t):
        f = t.column("frame").to_numpy().copy()
        f[[1, 2]] = f[[2, 1]]
        return _set_column(t, "frame", f)

    _rewrite(p, "frames.parquet", fn)


def _count_mismatch(p):
    def fn(t):
        n = t.column("n_points").to_numpy().copy()
        n[0] += 1
        return _set_column(t, "n_points", n)

    _rewrite(p, "frames.parquet", fn)


def _truncate(p):
    data = (p / "points.parquet").read_bytes()
    (p / "points.parquet").write_bytes(data[: len(data) // 2])


CORRUPTIONS = {
    "missing file": (lambda p: (p / "frames.parquet").unlink(), "frames.parquet: missing file"),
    "truncated parquet": (_truncate, "points.parquet: unreadable parquet"),
    "NaN coordinate": (_nan_coordinate, "non-finite x coordinate"),
    "unknown label": (_unknown_label, "label 999 not in the taxonomy"),
    "unsorted frames": (_unsorted, "frames not sorted and unique"),
    "non-orthonormal pose": (_bad_pose, "pose rotation is not orthonormal"),
    "count mismatch": (_count_mismatch, "n_points is"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_validate_reports_each_corruption(log, name, capsys):
    path, _ = log
    corrupt, expected = CORRUPTIONS[name]
    corrupt(path)
    assert main(["validate", str(path)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert any(expected in ln for ln in lines), lines
    assert "Traceback" not in captured.err + captured.out
    # one line per problem, each naming the file
    assert all(str(path) in ln for ln in lines)


def test_validate_accepts_a_valid_log(log, capsys):
    path, _ = log
    assert main(["validate", str(path)]) == 0
    assert "valid" in capsys.readouterr().out


def test_validate_missing_path(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_reader_streams_one_frame_at_a_time(tmp_path):
    # A longer log: reading frame i touches only its row group, so the reader's state is the
    # small frames table whatever the sequence length.
    path = tmp_path / "long"
    write_log(path, n_frames=40)
    r = LogReader(path)
    assert len(r._row_group_of) == 40
    assert r[39].frame == 78 and r[-1].frame == 78
    shutil.rmtree(path)
