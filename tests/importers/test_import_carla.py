"""import-logs --format carla: CARLA's left-handed recordings become right-handed logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fixtures.importing import (
    carla_matrix_reference,
    import_random_scan,
    import_write_ply,
    make_carla_recording,
)
from scipy.spatial.transform import Rotation

from bevbuild.importers import import_logs
from bevbuild.importers.carla import right_handed_poses
from bevbuild.logs import LogReader, validate_log
from bevbuild.recipe import load_recipe
from bevbuild.workspace import Workspace


@pytest.mark.parametrize("kind", ["ply", "ply-binary", "npy", "npy-raw", "bin"])
def test_roundtrip_every_file_kind(tmp_path, kind):
    rec = make_carla_recording(tmp_path / "town04", frames=3, kind=kind)
    ws = Workspace(tmp_path / "ws")
    summary = import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    assert summary["frames"] == 3
    assert validate_log(ws.log("town04")) == []
    log = LogReader(ws.log("town04"))
    assert log.meta["source"] == "carla" and log.meta["taxonomy"] == "carla"
    for i, frame in enumerate(log):
        record = rec["records"][i]
        assert frame.frame == rec["frames"][i]
        assert frame.timestamp == rec["timestamps"][i]
        # Right-handed sensor frame: y flips, x and z stay.
        np.testing.assert_array_equal(frame.xyz[:, 0], record["x"])
        np.testing.assert_array_equal(frame.xyz[:, 1], -record["y"])
        np.testing.assert_array_equal(frame.xyz[:, 2], record["z"])
        np.testing.assert_array_equal(frame.label, record["ObjTag"])
        np.testing.assert_array_equal(frame.instance, record["ObjIdx"])


def test_poses_follow_the_ros_bridge_convention(tmp_path):
    """Independent reference: the CARLA ROS bridge's conversion (roll, -pitch, -yaw; -y) with
    scipy's intrinsic Z-Y-X Euler angles."""
    rec = make_carla_recording(tmp_path / "rec", frames=4)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    poses = LogReader(ws.log("rec")).poses
    for pose, (x, y, z, roll, pitch, yaw) in zip(poses, rec["transforms"], strict=True):
        rotation = Rotation.from_euler("ZYX", [-yaw, -pitch, roll], degrees=True).as_matrix()
        np.testing.assert_allclose(pose[:3, :3], rotation, atol=1e-12)
        np.testing.assert_allclose(pose[:3, 3], [x, -y, z], atol=1e-12)


def test_a_point_seen_from_two_poses_lands_at_one_world_position(tmp_path):
    rng = np.random.default_rng(3)
    world_lh = import_random_scan(rng, 50).astype(np.float64) + [200.0, -40.0, 0.5]
    transforms = np.array(
        [[190.0, -45.0, 2.1, 3.0, -4.0, 25.0], [205.0, -31.0, 1.7, -6.0, 8.0, -140.0]]
    )
    rec = make_carla_recording(
        tmp_path / "rec", kind="ply", transforms=transforms, world_points_lh=world_lh
    )
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    log = LogReader(ws.log("rec"))
    world_rh = world_lh * [1.0, -1.0, 1.0]
    for frame in log:
        seen = frame.xyz.astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        np.testing.assert_allclose(seen, world_rh, atol=1e-4)  # float32 sensor coordinates


def test_yaw_pitch_roll_signs():
    def pose(roll=0.0, pitch=0.0, yaw=0.0):
        return right_handed_poses([0.0], [0.0], [0.0], [roll], [pitch], [yaw])[0, :3, :3]

    # CARLA yaw +90° turns towards CARLA +y (right): right-handed -y.
    np.testing.assert_allclose(pose(yaw=90) @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    # CARLA's own matrix says the same in its left-handed world.
    np.testing.assert_allclose(
        carla_matrix_reference(0, 0, 0, 0, 0, 90)[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )
    # CARLA pitch > 0 raises the nose; roll > 0 lowers the right side (right-handed -y).
    assert (pose(pitch=10) @ [1, 0, 0])[2] > 0
    assert (pose(roll=10) @ [0, -1, 0])[2] < 0
    for r in (pose(3, 4, 5), pose(-30, 60, 170)):
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_sensor_description_from_sensor_json(tmp_path):
    sensor = {
        "channels": "64",
        "range": "100.0",
        "upper_fov": "2.0",
        "lower_fov": "-24.9",
        "rotation_frequency": "20",
        "points_per_second": "1280000",
        "mount_height_m": 2.4,
    }
    rec = make_carla_recording(tmp_path / "rec", frames=2, sensor=sensor)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    meta = json.loads((ws.log("rec") / "meta.json").read_text())
    s = meta["sensor"]
    assert s["channels"] == 64 and s["max_range_m"] == 100.0
    assert s["vertical_fov_deg"] == [-24.9, 2.0]
    assert s["rate_hz"] == 20.0 and s["azimuth_steps"] == 1000
    assert s["mount_height_m"] == 2.4
    frame = LogReader(ws.log("rec"))[0]
    assert frame.t.max() < 1 / 20


def test_defaults_without_sensor_json_rate_from_frames_height_from_the_road(tmp_path):
    rng = np.random.default_rng(0)
    # Road points 1.95 m below the sensor around it, plus other points.
    road = np.column_stack([rng.uniform(-15, 15, (300, 2)), np.full(300, -1.95)])
    rec = make_carla_recording(tmp_path / "rec", frames=2, kind="npy")
    record = rec["records"][0]
    record["x"][:300], record["y"][:300], record["z"][:300] = road.T
    record["ObjTag"][:300] = 1
    record["ObjTag"][300:] = 3  # building
    np.save(rec["files"][0], record)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    s = json.loads((ws.log("rec") / "meta.json").read_text())["sensor"]
    assert s["metadata"] == "defaults" and s["channels"] == 32
    assert s["rate_hz"] == pytest.approx(10.0)  # frames 2 ticks of 0.05 s apart
    assert s["mount_height_m"] == pytest.approx(1.95, abs=1e-3)


def test_provided_time_field_is_used(tmp_path):
    rec = make_carla_recording(tmp_path / "rec", frames=2)
    times = []
    for path, record in zip(rec["files"], rec["records"], strict=True):
        t = np.linspace(0, 0.099, len(record)).astype(np.float32)
        import_write_ply(path, {**{k: record[k] for k in record.dtype.names}, "t": t})
        times.append(t)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, load_recipe("quickstart"), rec["root"], "carla", progress=False)
    log = LogReader(ws.log("rec"))
    assert log.meta["sensor"]["point_time"] == "field"
    for frame, t in zip(log, times, strict=True):
        np.testing.assert_array_equal(frame.t, t)
