"""Corrupt inputs: one line `error: <file>: ...`, exit code 2, nothing half-written; and the CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from fixtures.importing import (
    import_write_ply,
    make_carla_recording,
    make_kitti_layout,
    make_nuscenes_layout,
)

from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.importers import import_logs
from bevbuild.logs import validate_log
from bevbuild.recipe import load_recipe
from bevbuild.workspace import Workspace


def _run(capsys, ws, src, fmt, *extra):
    rc = main(["-w", str(ws), "import-logs", str(src), "--format", fmt, "-q", *extra])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _assert_one_line_error(capsys, ws, src, fmt, culprit, message):
    rc, _, err = _run(capsys, ws, src, fmt)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"error: {culprit}: ")
    assert message in lines[0]
    logs = ws / "logs"
    assert not logs.exists() or not any(logs.iterdir())  # no log, no temporary folder


def _kitti(tmp_path):
    return make_kitti_layout(tmp_path / "src" / "04", frames=3, points=300)["root"]


def test_kitti_bin_size_not_a_multiple_of_16(tmp_path, capsys):
    root = _kitti(tmp_path)
    scan = root / "velodyne" / "000002.bin"  # the last frame: the log was being written
    with open(scan, "ab") as f:
        f.write(b"\0" * 6)
    _assert_one_line_error(capsys, tmp_path / "ws", root, "semantickitti", scan, "multiple of 16")


def test_kitti_label_count_differs_from_its_scan(tmp_path, capsys):
    root = _kitti(tmp_path)
    label = root / "labels" / "000001.label"
    np.fromfile(label, dtype="<u4")[:-3].tofile(label)
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", label, "labels (uint32) for the"
    )


def test_kitti_missing_poses_file(tmp_path, capsys):
    root = _kitti(tmp_path)
    (root / "poses.txt").unlink()
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", root / "poses.txt", "missing poses.txt"
    )


def test_kitti_short_poses_file(tmp_path, capsys):
    root = _kitti(tmp_path)
    lines = (root / "poses.txt").read_text().splitlines()
    (root / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", root / "poses.txt", "short file: 2 poses"
    )


def test_kitti_bad_poses_line(tmp_path, capsys):
    root = _kitti(tmp_path)
    lines = (root / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:11])
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", root / "poses.txt", "line 2 has 11 numbers"
    )


def test_kitti_label_without_scan(tmp_path, capsys):
    root = _kitti(tmp_path)
    extra = root / "labels" / "000007.label"
    extra.write_bytes(b"")
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", extra, "mismatched frame numbering"
    )


def test_kitti_scan_without_label(tmp_path, capsys):
    root = _kitti(tmp_path)
    (root / "labels" / "000001.label").unlink()
    _assert_one_line_error(
        capsys,
        tmp_path / "ws",
        root,
        "semantickitti",
        root / "labels" / "000001.label",
        "mismatched frame numbering",
    )


def test_kitti_missing_calib(tmp_path, capsys):
    root = _kitti(tmp_path)
    (root / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    _assert_one_line_error(
        capsys, tmp_path / "ws", root, "semantickitti", root / "calib.txt", "no `Tr:` line"
    )


def test_not_a_kitti_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _assert_one_line_error(
        capsys,
        tmp_path / "ws",
        tmp_path / "empty",
        "semantickitti",
        tmp_path / "empty" / "velodyne",
        "not a SemanticKITTI sequence folder",
    )


def _carla(tmp_path, kind="ply"):
    return make_carla_recording(tmp_path / "src" / "rec", frames=3, points=200, kind=kind)


def test_carla_bad_ply_header(tmp_path, capsys):
    rec = _carla(tmp_path)
    path = rec["files"][2]
    data = path.read_bytes().replace(b"property uint32 ObjTag", b"property uint33 ObjTag")
    path.write_bytes(data)
    _assert_one_line_error(capsys, tmp_path / "ws", rec["root"], "carla", path, "bad PLY header")


def test_carla_ply_without_carla_fields(tmp_path, capsys):
    rec = _carla(tmp_path)
    path = rec["files"][1]
    import_write_ply(path, {c: rec["records"][1][c] for c in ("x", "y", "z")})
    _assert_one_line_error(
        capsys, tmp_path / "ws", rec["root"], "carla", path, "no objidx/objtag field"
    )


def test_carla_missing_poses_file(tmp_path, capsys):
    rec = _carla(tmp_path)
    (rec["root"] / "poses.csv").unlink()
    _assert_one_line_error(
        capsys, tmp_path / "ws", rec["root"], "carla", rec["root"] / "poses.csv", "missing poses"
    )


def test_carla_short_poses_file(tmp_path, capsys):
    rec = _carla(tmp_path)
    path = rec["root"] / "poses.csv"
    rows = list(csv.reader(path.open()))
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows[:-1])
    _assert_one_line_error(
        capsys, tmp_path / "ws", rec["root"], "carla", path, f"no row for frame {rec['frames'][-1]}"
    )


def test_carla_mismatched_frame_numbering(tmp_path, capsys):
    rec = _carla(tmp_path)
    moved = rec["files"][1].with_name("000999.ply")
    rec["files"][1].rename(moved)
    _assert_one_line_error(
        capsys,
        tmp_path / "ws",
        rec["root"],
        "carla",
        rec["root"] / "poses.csv",
        "no row for frame 999 (000999.ply)",
    )


def test_carla_poses_missing_a_column(tmp_path, capsys):
    rec = _carla(tmp_path)
    path = rec["root"] / "poses.csv"
    path.write_text(path.read_text().replace("pitch", "pich", 1))
    _assert_one_line_error(capsys, tmp_path / "ws", rec["root"], "carla", path, "column(s) pitch")


def test_carla_bin_size_not_a_multiple_of_24(tmp_path, capsys):
    rec = _carla(tmp_path, kind="bin")
    path = rec["files"][2]
    with open(path, "ab") as f:
        f.write(b"\0" * 10)
    _assert_one_line_error(capsys, tmp_path / "ws", rec["root"], "carla", path, "multiple of 24")


def test_carla_unknown_tag(tmp_path, capsys):
    rec = _carla(tmp_path, kind="npy")
    record = rec["records"][2]
    record["ObjTag"][5] = 40
    np.save(rec["files"][2], record)
    _assert_one_line_error(
        capsys, tmp_path / "ws", rec["root"], "carla", rec["files"][2], "unknown label 40"
    )


def test_unknown_format(tmp_path):
    root = _kitti(tmp_path)
    with pytest.raises(BevbuildError, match="unknown format 'waymo'"):
        import_logs(Workspace(tmp_path / "ws"), load_recipe(), root, "waymo", progress=False)


def test_cli_imports_with_progress_summary_and_warnings(tmp_path, capsys):
    seq = make_kitti_layout(tmp_path / "src" / "11", frames=3, labelled=False)
    ws = tmp_path / "ws"
    rc = main(
        [
            "-w",
            str(ws),
            "-p",
            "semantickitti",
            "import-logs",
            str(seq["root"]),
            "-f",
            "semantickitti",
        ]
    )
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "imported 11 (semantickitti)" in out
    assert "odometry only" in out
    assert [line for line in err.splitlines() if line.startswith("warning: ")] == [
        line for line in err.splitlines() if line.strip()
    ]
    assert "no labels" in err
    assert validate_log(ws / "logs" / "11") == []

    # Importing again replaces the log; --sequence names it; options after the command work.
    rc = main(
        ["import-logs", str(seq["root"]), "-f", "semantickitti", "-s", "kitti-11", "-w", str(ws)]
    )
    capsys.readouterr()
    assert rc == 0
    assert sorted(p.name for p in (ws / "logs").iterdir()) == ["11", "kitti-11"]


@pytest.mark.parametrize("name", ["../evil", ".hidden", "a b"])
def test_bad_sequence_names(tmp_path, capsys, name):
    root = _kitti(tmp_path)
    rc, _, err = _run(capsys, tmp_path / "ws", root, "semantickitti", "--sequence", name)
    assert rc == 2 and "sequence name" in err and len(err.strip().splitlines()) == 1


def test_one_registry_of_formats_names_the_readers_the_log_sources_and_the_cli_choices():
    from bevbuild import logs
    from bevbuild.commands.import_logs import LogFormat
    from bevbuild.importers import FORMATS, reader_class

    assert FORMATS == ("semantickitti", "carla", "nuscenes")
    assert all(reader_class(fmt).format == fmt for fmt in FORMATS)
    assert logs.SOURCES == ("procedural", *FORMATS)
    assert tuple(f.value for f in LogFormat) == FORMATS


def _nuscenes(tmp_path):
    return make_nuscenes_layout(tmp_path / "src" / "nuscenes", scenes=2, frames=3, points=200)


def _rewrite_table(layout, name, edit):
    path = layout["root"] / "v1.0-mini" / f"{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))
    return path


def test_nuscenes_lidarseg_row_of_a_sample_data_token_that_is_missing(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    path = _rewrite_table(
        layout, "lidarseg", lambda rows: rows[3].update(sample_data_token="f" * 32)
    )
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", path, "row 3: sample_data_token 'fff"
    )


def test_nuscenes_missing_ego_pose_token(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    key = next(r for r in layout["tables"]["sample_data"] if r["is_key_frame"])
    path = _rewrite_table(
        layout,
        "ego_pose",
        lambda rows: rows.remove(next(r for r in rows if r["token"] == key["ego_pose_token"])),
    )
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", path, "is not in ego_pose.json"
    )


def test_nuscenes_scan_size_not_a_multiple_of_20(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    scan = layout["files"]["scene-0001"][2]["points"]  # the log was being written
    with open(scan, "ab") as f:
        f.write(b"\0" * 8)
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", scan, "multiple of 20"
    )


def test_nuscenes_label_file_of_the_wrong_length(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    labels = layout["files"]["scene-0001"][1]["labels"]
    labels.write_bytes(labels.read_bytes()[:-5])
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", labels, "labels (uint8) for the"
    )


def test_nuscenes_truncated_table(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    path = layout["root"] / "v1.0-mini" / "sample_data.json"
    path.write_text(path.read_text()[:-200])
    _assert_one_line_error(capsys, tmp_path / "ws", layout["root"], "nuscenes", path, "row ")


def test_nuscenes_category_table_without_lidarseg_indices(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    path = _rewrite_table(layout, "category", lambda rows: [r.pop("index") for r in rows])
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", path, "no lidarseg 'index'"
    )


def test_nuscenes_rotation_that_is_not_a_unit_quaternion(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    path = _rewrite_table(
        layout, "calibrated_sensor", lambda rows: rows[0].update(rotation=[1.0, 0.5, 0.0, 0.0])
    )
    _assert_one_line_error(
        capsys, tmp_path / "ws", layout["root"], "nuscenes", path, "not a unit quaternion"
    )


def test_nuscenes_unknown_scene(tmp_path, capsys):
    layout = _nuscenes(tmp_path)
    rc, _, err = _run(capsys, tmp_path / "ws", layout["root"], "nuscenes", "--scenes", "scene-9")
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "no scene 'scene-9'" in err
