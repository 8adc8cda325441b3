"""import-logs --format semantickitti: points, labels, instances, poses and times survive."""

from __future__ import annotations

import json
import shutil
import tracemalloc
import warnings

import numpy as np
import pytest
from fixtures.importing import make_kitti_layout

from bevbuild.errors import BevbuildError
from bevbuild.importers import ImportLogsWarning, import_logs
from bevbuild.logs import LogReader, validate_log
from bevbuild.recipe import load_recipe, parse_recipe
from bevbuild.workspace import Workspace


def _recipe(**import_section):
    return parse_recipe(
        {"taxonomy": "semantickitti", "import": import_section, "splits": {"val": ["08"]}},
        "<test>",
    )


def test_roundtrip_points_labels_instances_poses_times(tmp_path):
    seq = make_kitti_layout(tmp_path / "sequences" / "08", frames=4)
    ws = Workspace(tmp_path / "ws")
    summary = import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)

    assert summary["sequence"] == "08"
    assert summary["frames"] == 4
    assert summary["points"] == sum(len(x) for x in seq["xyz"])
    assert validate_log(ws.log("08")) == []
    log = LogReader(ws.log("08"))
    assert log.meta["source"] == "semantickitti"
    assert log.meta["taxonomy"] == "semantickitti"
    assert log.meta["sensor"]["channels"] == 64
    assert log.meta["import"]["labelled"] is True
    for i, frame in enumerate(log):
        assert frame.frame == i
        np.testing.assert_array_equal(frame.xyz, seq["xyz"][i])
        np.testing.assert_array_equal(frame.label, seq["semantic"][i])
        np.testing.assert_array_equal(frame.instance, seq["instance"][i])
        assert frame.timestamp == pytest.approx(seq["times"][i], rel=1e-6)
        # The camera poses were written from known LiDAR poses: the import recovers them.
        np.testing.assert_allclose(frame.pose, seq["lidar_poses"][i], atol=1e-9)
    assert (ws.log("08") / "recipe.toml").is_file()


def test_lidar_poses_match_kiss_icp_kitti_loader(tmp_path):
    """kiss-icp's own KITTI odometry loader turns the same files into the same LiDAR poses."""
    from kiss_icp.datasets.kitti import KITTIOdometryDataset

    seq = make_kitti_layout(tmp_path / "sequences" / "00", frames=5)
    (tmp_path / "poses").mkdir()
    shutil.copy(seq["root"] / "poses.txt", tmp_path / "poses" / "00.txt")
    reference = KITTIOdometryDataset(tmp_path, "00").gt_poses

    ws = Workspace(tmp_path / "ws")
    import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
    np.testing.assert_allclose(LogReader(ws.log("00")).poses, reference, atol=1e-5)


def test_known_camera_pose_gives_the_expected_lidar_pose(tmp_path):
    # Tr: velodyne x (forward) -> camera z, y (left) -> camera -x, z (up) -> camera -y, and the
    # camera sits at (0.1, -0.2, -0.3) in the velodyne frame's camera axes.
    tr = np.array(
        [[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, -0.3], [0, 0, 0, 1.0]]
    )
    # Frame 1: the camera moved 2 m forward and 1 m right. Frame 2: it turned 90° left about
    # its own vertical axis (camera -y), without moving.
    forward_right = np.eye(4)
    forward_right[:3, 3] = [1.0, 0.0, 2.0]
    turn_left = np.eye(4)
    turn_left[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    camera_poses = np.stack([np.eye(4), forward_right, turn_left])
    seq = make_kitti_layout(tmp_path / "07", frames=3, tr=tr, camera_poses=camera_poses)

    ws = Workspace(tmp_path / "ws")
    import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
    poses = LogReader(ws.log("07")).poses

    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    # 2 m forward (+x) and 1 m right (-y) in the LiDAR frame.
    expected_1 = np.eye(4)
    expected_1[:3, 3] = [2.0, -1.0, 0.0]
    np.testing.assert_allclose(poses[1], expected_1, atol=1e-12)
    # A left turn is +90° about z; the camera centre c = (0.3, 0.1, -0.2) (velodyne frame)
    # stays put, so the LiDAR origin moves to (I - Rz) c = (0.4, -0.2, 0).
    expected_2 = np.array(
        [[0.0, -1.0, 0.0, 0.4], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
    )
    np.testing.assert_allclose(poses[2], expected_2, atol=1e-12)


def test_point_time_follows_the_azimuth_like_kiss_icp_kitti_raw(tmp_path):
    from kiss_icp.datasets.kitti_raw import KITTIRawDataset

    seq = make_kitti_layout(tmp_path / "03", frames=1, points=2000)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
    frame = LogReader(ws.log("03"))[0]
    rate = LogReader(ws.log("03")).meta["sensor"]["rate_hz"]
    assert rate == 10.0
    assert frame.t.min() >= 0 and frame.t.max() < 0.1
    reference = KITTIRawDataset.get_timestamps(frame.xyz.astype(np.float64))  # sweep fraction
    gap = np.mod(frame.t * rate - reference + 0.5, 1.0) - 0.5
    np.testing.assert_allclose(gap, 0.0, atol=1e-6)


def test_sequence_without_labels_imports_for_odometry_with_a_warning(tmp_path):
    seq = make_kitti_layout(tmp_path / "11", frames=3, labelled=False)
    ws = Workspace(tmp_path / "ws")
    with pytest.warns(ImportLogsWarning, match="no labels.*odometry only"):
        summary = import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
    assert summary["labelled"] is False
    log = LogReader(ws.log("11"))
    assert log.meta["import"]["labelled"] is False
    assert log.has_poses
    for i, frame in enumerate(log):
        np.testing.assert_array_equal(frame.xyz, seq["xyz"][i])
        assert not frame.label.any() and not frame.instance.any()
    assert validate_log(ws.log("11")) == []


def _with_unknown_label(seq, frame: int, value: int):
    path = seq["root"] / "labels" / f"{frame:06d}.label"
    raw = np.fromfile(path, dtype="<u4")
    raw[3] = value | (5 << 16)
    raw[9] = value
    raw.tofile(path)
    return path


def test_unknown_label_is_an_error_naming_file_and_value(tmp_path):
    seq = make_kitti_layout(tmp_path / "05", frames=3)
    path = _with_unknown_label(seq, 2, 77)
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(BevbuildError, match="unknown label 77") as err:
        import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
    assert err.value.path == path
    assert not ws.log("05").exists()
    assert not list(ws.logs.glob(".*"))  # no temporary folder left behind


def test_unknown_labels_mapped_to_unlabeled_when_the_recipe_says_so(tmp_path):
    seq = make_kitti_layout(tmp_path / "05", frames=3)
    _with_unknown_label(seq, 1, 77)
    ws = Workspace(tmp_path / "ws")
    with pytest.warns(ImportLogsWarning, match="2 point.*imported as unlabeled"):
        summary = import_logs(
            ws, _recipe(unknown_labels="unlabeled"), seq["root"], "semantickitti", progress=False
        )
    assert summary["unknown_mapped"] == 2
    frame = LogReader(ws.log("05"))[1]
    assert frame.label[3] == 0 and frame.label[9] == 0
    assert frame.instance[3] == 5
    keep = np.ones(len(frame.label), bool)
    keep[[3, 9]] = False
    np.testing.assert_array_equal(frame.label[keep], seq["semantic"][1][keep])
    meta = json.loads((ws.log("05") / "meta.json").read_text())
    assert meta["import"]["unknown_mapped"] == 2


def test_sequence_name_override_and_taxonomy_mismatch_warning(tmp_path):
    seq = make_kitti_layout(tmp_path / "08", frames=2)
    ws = Workspace(tmp_path / "ws")
    with pytest.warns(ImportLogsWarning, match="taxonomy = 'semantickitti'"):
        import_logs(ws, load_recipe("quickstart"), seq["root"], "semantickitti", "kitti-08", False)
    assert ws.sequences() == ["kitti-08"]


def test_memory_does_not_grow_with_the_sequence_length(tmp_path):
    """Peak traced memory (numpy buffers included) of 24 frames stays that of 4 frames."""

    def peak(frames: int) -> int:
        seq = make_kitti_layout(tmp_path / f"{frames:02d}", frames=frames, points=20000)
        ws = Workspace(tmp_path / f"ws{frames}")
        tracemalloc.start()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import_logs(ws, _recipe(), seq["root"], "semantickitti", progress=False)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    peak(1)  # one-time allocations (imports, the taxonomy) out of the way
    short, long = peak(4), peak(24)
    scan_bytes = 20000 * 16
    assert long < short + 2 * scan_bytes, (short, long)


def test_semantickitti_recipe_parses():
    recipe = load_recipe("semantickitti")
    assert recipe.taxonomy == "semantickitti"
    assert recipe.import_.unknown_labels in ("error", "unlabeled")
    assert recipe.accumulate.poses == "kiss-icp"
    extent = recipe.accumulate.grid_size * recipe.accumulate.resolution_m
    assert extent == pytest.approx(80.0)
    assert "08" in [s for names in recipe.splits.values() for s in names]
    assert recipe.eval_splits()


def _kitti_tree(root, names=("00", "01", "02")):
    return {
        n: make_kitti_layout(root / "dataset" / "sequences" / n, frames=2, seed=int(n))
        for n in names
    }


def test_a_whole_tree_imports_every_sequence_or_those_named(tmp_path):
    from bevbuild.importers import import_tree

    tree = _kitti_tree(tmp_path / "kitti")
    ws = Workspace(tmp_path / "ws")
    result = import_tree(ws, _recipe(), tmp_path / "kitti", "semantickitti", progress=False)
    assert [s["sequence"] for s in result["sequences"]] == ["00", "01", "02"]
    for name, seq in tree.items():
        assert validate_log(ws.log(name)) == []
        np.testing.assert_array_equal(LogReader(ws.log(name))[1].xyz, seq["xyz"][1])

    ws2 = Workspace(tmp_path / "ws2")
    src = tmp_path / "kitti" / "dataset" / "sequences"  # the sequences/ folder itself
    import_tree(ws2, _recipe(), src, "semantickitti", ["02", "00"], progress=False)
    assert ws2.sequences() == ["00", "02"]
    with pytest.raises(BevbuildError, match="no sequence '05' here"):
        import_tree(ws2, _recipe(), src, "semantickitti", ["05"], progress=False)


def test_an_interrupted_tree_import_resumes_with_the_sequences_it_lacks(tmp_path):
    from bevbuild.importers import import_tree

    tree = _kitti_tree(tmp_path / "kitti")
    scan = tree["01"]["root"] / "velodyne" / "000001.bin"
    good = scan.read_bytes()
    scan.write_bytes(good[:-4])  # 01 fails half-way: 00 is done, 01 and 02 are not
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(BevbuildError, match="multiple of 16"):
        import_tree(ws, _recipe(), tmp_path / "kitti", "semantickitti", progress=False)
    assert ws.sequences() == ["00"]
    first = (ws.log("00") / "points.parquet").stat().st_mtime_ns

    scan.write_bytes(good)
    result = import_tree(ws, _recipe(), tmp_path / "kitti", "semantickitti", progress=False)
    assert result["kept"] == ["00"]
    assert [s["sequence"] for s in result["sequences"]] == ["01", "02"]
    assert (ws.log("00") / "points.parquet").stat().st_mtime_ns == first
    assert ws.sequences() == ["00", "01", "02"]

    # A changed input file, another label policy or --force imports again.
    np.savetxt(tree["02"]["root"] / "times.txt", tree["02"]["times"] + 1.0, "%.6e")
    result = import_tree(ws, _recipe(), tmp_path / "kitti", "semantickitti", progress=False)
    assert result["kept"] == ["00", "01"] and result["sequences"][0]["sequence"] == "02"
    assert LogReader(ws.log("02")).timestamps[0] == pytest.approx(tree["02"]["times"][0] + 1)
    relaxed = _recipe(unknown_labels="unlabeled")
    result = import_tree(ws, relaxed, tmp_path / "kitti", "semantickitti", progress=False)
    assert result["kept"] == []
    result = import_tree(
        ws, relaxed, tmp_path / "kitti", "semantickitti", force=True, progress=False
    )
    assert len(result["sequences"]) == 3


def test_cli_imports_a_tree_under_one_progress_bar(tmp_path, capsys):
    from bevbuild.cli import main

    _kitti_tree(tmp_path / "kitti", ("03", "04"))
    ws = tmp_path / "ws"
    args = ["-w", str(ws), "-p", "semantickitti", "import-logs", str(tmp_path / "kitti")]
    rc = main([*args, "-f", "semantickitti", "--sequences", "03,04"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "imported 2 sequences (semantickitti), 4 frames" in out
    assert [line.split()[1] for line in out.splitlines() if line.startswith("│ 0")] == ["03", "04"]
    rc = main([*args, "-f", "semantickitti"])
    out, err = capsys.readouterr()
    assert rc == 0 and "kept (already imported from the same files; --force redoes): 03, 04" in out
    rc = main([*args, "-f", "semantickitti", "-s", "one"])
    assert rc == 2 and "--sequence names one sequence, but 2" in capsys.readouterr().err
