"""Small recorded sequences for the import tests, written with numpy the way the real tools write
them: the SemanticKITTI layout and CARLA semantic-LiDAR recordings (PLY, .npy, .bin). Each
writer returns what the files hold, so a test can compare an import against it."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# `Tr` of KITTI odometry sequence 00 (velodyne -> camera 0), as calib.txt prints it.
KITTI_TR_00 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# A few SemanticKITTI ids (all in taxonomy/semantickitti.toml) and CARLA tags 0..28.
KITTI_SEMANTIC_IDS = np.array([0, 1, 10, 11, 30, 40, 44, 48, 50, 51, 60, 70, 72, 80, 81, 252])
CARLA_TAGS = np.arange(29)

PLY_NAMES = {"f4": "float32", "f8": "float64", "u4": "uint32", "i4": "int32", "u1": "uchar"}


def import_write_ply(
    path: Path,
    columns: dict[str, np.ndarray],
    fmt: str = "ascii",
    comments: tuple[str, ...] = (),
    trailing_element: bool = False,
) -> Path:
    """A PLY file of one vertex element (plus, optionally, an empty face element after it)."""
    n = len(next(iter(columns.values())))
    header = ["ply", f"format {fmt} 1.0", *(f"comment {c}" for c in comments)]
    header.append(f"element vertex {n}")
    for name, values in columns.items():
        header.append(f"property {PLY_NAMES[values.dtype.str[1:]]} {name}")
    if trailing_element:
        header += ["element face 0", "property list uchar int vertex_indices"]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    with open(path, "wb") as f:
        f.write(head)
        if fmt == "ascii":
            table = np.stack([v.astype(np.float64) for v in columns.values()], axis=1)
            # Enough digits for every value to read back exactly.
            digits = {"f4": "%.9g", "f8": "%.17g"}
            fmts = [digits.get(v.dtype.str[1:], "%d") for v in columns.values()]
            np.savetxt(f, table, fmt=fmts, delimiter=" ")
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            dtype = np.dtype([(k, endian + v.dtype.str[1:]) for k, v in columns.items()])
            table = np.empty(n, dtype=dtype)
            for k, v in columns.items():
                table[k] = v
            f.write(table.tobytes())
    return path


def import_random_scan(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float32 points around a sensor: 2-50 m, every azimuth, beams from -25° to +2°."""
    r = rng.uniform(2.0, 50.0, n)
    azimuth = rng.uniform(-np.pi, np.pi, n)
    elevation = np.radians(rng.uniform(-25.0, 2.0, n))
    return np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
        ],
        axis=1,
    ).astype(np.float32)


def import_lidar_trajectory(n: int) -> np.ndarray:
    """(n, 4, 4) smooth LiDAR poses: driving forward while turning, with some roll and pitch."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    i = np.arange(n, dtype=np.float64)
    angles = np.stack([0.01 * np.sin(i), 0.02 * np.cos(0.5 * i), 0.08 * i], axis=1)
    poses[:, :3, :3] = Rotation.from_euler("xyz", angles).as_matrix()
    poses[:, :3, 3] = np.stack([1.3 * i, 0.05 * i**2, 0.01 * i], axis=1)
    return poses


def make_kitti_layout(
    root: Path,
    *,
    frames: int = 4,
    points: int = 600,
    labelled: bool = True,
    seed: int = 0,
    tr: np.ndarray = KITTI_TR_00,
    lidar_poses: np.ndarray | None = None,
    camera_poses: np.ndarray | None = None,
) -> dict:
    """A sequence folder `root` in the SemanticKITTI layout; returns what it holds.

    Camera poses are written from known LiDAR poses (P_i = Tr · L_i · Tr⁻¹) unless given.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "velodyne").mkdir(parents=True, exist_ok=True)
    if labelled:
        (root / "labels").mkdir(exist_ok=True)
    if camera_poses is None:
        lidar_poses = import_lidar_trajectory(frames) if lidar_poses is None else lidar_poses
        camera_poses = tr @ lidar_poses @ np.linalg.inv(tr)
    times = 0.1036 * np.arange(frames) + rng.uniform(0, 1e-3, frames)
    out = {"root": root, "tr": tr, "lidar_poses": lidar_poses, "camera_poses": camera_poses}
    out.update(times=times, xyz=[], semantic=[], instance=[], remission=[])
    for i in range(frames):
        xyz = import_random_scan(rng, points + 7 * i)
        remission = rng.uniform(0, 1, len(xyz)).astype(np.float32)
        np.hstack([xyz, remission[:, None]]).astype("<f4").tofile(
            root / "velodyne" / f"{i:06d}.bin"
        )
        semantic = rng.choice(KITTI_SEMANTIC_IDS, len(xyz)).astype(np.uint32)
        instance = rng.integers(0, 2**16, len(xyz)).astype(np.uint32)
        if labelled:
            (semantic | (instance << 16)).astype("<u4").tofile(root / "labels" / f"{i:06d}.label")
        out["xyz"].append(xyz)
        out["remission"].append(remission)
        out["semantic"].append(semantic)
        out["instance"].append(instance)
    np.savetxt(root / "poses.txt", camera_poses[:, :3, :4].reshape(len(camera_poses), 12), "%.12e")
    np.savetxt(root / "times.txt", times, "%.6e")
    p0 = " ".join(["0.0"] * 12)
    tr_line = " ".join(f"{v:.12e}" for v in tr[:3, :4].reshape(-1))
    (root / "calib.txt").write_text(f"P0: {p0}\nP1: {p0}\nP2: {p0}\nP3: {p0}\nTr: {tr_line}\n")
    return out


def carla_matrix_reference(x, y, z, roll, pitch, yaw) -> np.ndarray:
    """CARLA's `Transform::GetMatrix()` (LibCarla geom/Transform.h), one transform, left-handed."""
    cy, sy = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    cp, sp = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    return np.array(
        [
            [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
            [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
            [sp, -cp * sr, cp * cr, z],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


CARLA_RECORD = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("CosAngle", "<f4"),
        ("ObjIdx", "<u4"),
        ("ObjTag", "<u4"),
    ]
)


def write_carla_points(path: Path, record: np.ndarray, kind: str) -> Path:
    """One frame's file as a CARLA user writes it: kind = ply | ply-binary | npy | npy-raw | bin."""
    if kind in ("ply", "ply-binary"):
        fmt = "ascii" if kind == "ply" else "binary_little_endian"
        columns = {name: record[name] for name in CARLA_RECORD.names}
        return import_write_ply(path.with_suffix(".ply"), columns, fmt)
    if kind == "npy":  # CARLA's open3d_lidar.py: np.frombuffer(raw_data, dtype=<the record>)
        np.save(path.with_suffix(".npy"), record)
        return path.with_suffix(".npy")
    if kind == "npy-raw":  # the same buffer viewed as (N, 6) float32
        np.save(path.with_suffix(".npy"), record.view("<f4").reshape(-1, 6))
        return path.with_suffix(".npy")
    record.tofile(path.with_suffix(".bin"))  # `bytes(measurement.raw_data)`
    return path.with_suffix(".bin")


def make_carla_recording(
    root: Path,
    *,
    frames: int = 4,
    points: int = 500,
    kind: str = "ply",
    seed: int = 0,
    first_frame: int = 1200,
    transforms: np.ndarray | None = None,
    world_points_lh: np.ndarray | None = None,
    sensor: dict | None = None,
) -> dict:
    """A CARLA recording folder: lidar/<frame>.<ext>, poses.csv (and sensor.json if given).

    `transforms` (frames, 6) are CARLA x, y, z, roll, pitch, yaw. With `world_points_lh`, every
    frame sees those same CARLA-world points (in its own left-handed sensor frame).
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "lidar").mkdir(parents=True, exist_ok=True)
    if transforms is None:
        i = np.arange(frames, dtype=np.float64)
        transforms = np.stack(
            [
                100 + 2.0 * i,
                -50 + 0.5 * i,
                1.9 + 0.01 * i,
                0.5 * np.sin(i),
                1.5 * np.cos(i),
                30 + 7 * i,
            ],
            axis=1,
        )
    frame_ids = first_frame + 2 * np.arange(len(transforms))
    timestamps = 12.5 + 0.05 * (frame_ids - first_frame)
    out = {"root": root, "frames": frame_ids, "timestamps": timestamps, "transforms": transforms}
    out.update(records=[], files=[])
    for k, (frame, tf) in enumerate(zip(frame_ids, transforms, strict=True)):
        if world_points_lh is None:
            xyz = import_random_scan(rng, points + 5 * k)
        else:
            m = carla_matrix_reference(*tf)
            homogeneous = np.hstack([world_points_lh, np.ones((len(world_points_lh), 1))])
            xyz = (np.linalg.inv(m) @ homogeneous.T).T[:, :3].astype(np.float32)
        record = np.zeros(len(xyz), dtype=CARLA_RECORD)
        record["x"], record["y"], record["z"] = xyz.T
        record["CosAngle"] = rng.uniform(0, 1, len(xyz))
        record["ObjIdx"] = rng.integers(0, 2**32, len(xyz), dtype=np.uint64)
        record["ObjTag"] = rng.choice(CARLA_TAGS, len(xyz))
        out["files"].append(write_carla_points(root / "lidar" / f"{frame:06d}", record, kind))
        out["records"].append(record)
    with open(root / "poses.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frame", "timestamp", "x", "y", "z", "roll", "pitch", "yaw"])
        for frame, ts, tf in zip(frame_ids, timestamps, transforms, strict=True):
            writer.writerow([int(frame), repr(float(ts)), *(repr(float(v)) for v in tf)])
    if sensor is not None:
        (root / "sensor.json").write_text(json.dumps(sensor))
    return out
