"""CARLA semantic-LiDAR recordings (`sensor.lidar.ray_cast_semantic`), one folder per sequence.

    poses.csv         frame,timestamp,x,y,z,roll,pitch,yaw: the sensor's transform per frame as
                      CARLA reports it (metres, degrees, CARLA's left-handed world)
    lidar/<frame>.ply per-frame points as `SemanticLidarMeasurement.save_to_disk` writes them
                      (x y z CosAngle ObjIdx ObjTag), or <frame>.npy / <frame>.bin: the raw buffer
                      of the same six fields (float32 x4, uint32 x2, 24 bytes per point)
    sensor.json       optional: the blueprint attributes (channels, range, upper_fov, lower_fov,
                      rotation_frequency, points_per_second) and mount_height_m

The point files may also sit directly in the folder. File names end with the frame number.

Coordinates. CARLA (Unreal) is left-handed: x forward, y right, z up, both in the world and in
the sensor's own frame, where the points are. bevbuild is right-handed (x forward, y left, z
up). With S = diag(1, −1, 1): a point p becomes S·p, and a pose T (CARLA's
`Transform.get_matrix()`, sensor -> world) becomes S·T·S. In angles that is roll → roll,
pitch → −pitch, yaw → −yaw and y → −y (the ROS bridge's conversion): a CARLA yaw of +90° turns
the sensor towards CARLA +y, which is right-handed −y.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..carla_tags import GROUND_TAGS
from ..errors import BevbuildError
from .ply import read_ply
from .source import SequenceFolder, SourceFrame, check_finite, numbered_files, sweep_time

# SemanticLidarDetection as CARLA lays it out in `raw_data`.
CARLA_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("CosAngle", "<f4"),
        ("ObjIdx", "<u4"),
        ("ObjTag", "<u4"),
    ]
)
POSE_COLUMNS = ("frame", "timestamp", "x", "y", "z", "roll", "pitch", "yaw")
POINT_SUFFIXES = (".ply", ".npy", ".bin")
TIME_FIELDS = ("t", "time")  # an optional per-point field: seconds within the sweep

# CARLA 0.9.15's blueprint defaults of sensor.lidar.ray_cast_semantic, used for what a
# recording's sensor.json does not say.
CARLA_DEFAULTS = {
    "channels": 32,
    "range": 10.0,
    "upper_fov": 10.0,
    "lower_fov": -30.0,
    "horizontal_fov": 360.0,
    "rotation_frequency": 10.0,
    "points_per_second": 56000,
}
DEFAULT_MOUNT_HEIGHT_M = 1.8
# GROUND_TAGS (road, sidewalk, terrain, road marking, ground; bevbuild/world/tags.py, the one
# spelling of CARLA's tag ids): their points' median depth below the sensor estimates the
# mount height when sensor.json does not give it.

FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


def carla_matrix(x, y, z, roll, pitch, yaw) -> np.ndarray:
    """(N, 4, 4) left-handed sensor -> world matrices exactly as CARLA's `Transform::GetMatrix`."""
    cy, sy = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    cp, sp = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    m = np.zeros((len(np.atleast_1d(x)), 4, 4))
    m[:, 0] = np.stack([cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x], axis=-1)
    m[:, 1] = np.stack([cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y], axis=-1)
    m[:, 2] = np.stack([sp, -cp * sr, cp * cr, z], axis=-1)
    m[:, 3, 3] = 1.0
    return m


def right_handed_poses(x, y, z, roll, pitch, yaw) -> np.ndarray:
    """(N, 4, 4) right-handed sensor -> world poses of CARLA transforms: S · M · S."""
    return FLIP_Y @ carla_matrix(x, y, z, roll, pitch, yaw) @ FLIP_Y


def read_poses_csv(path: Path) -> dict[int, tuple[float, np.ndarray]]:
    """frame -> (timestamp, right-handed pose) from a recording's poses.csv."""
    if not path.is_file():
        raise BevbuildError(f"missing poses file (columns {','.join(POSE_COLUMNS)})", path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise BevbuildError(f"cannot read poses file: {exc}", path) from None
    if not rows:
        raise BevbuildError(f"empty poses file: no header ({','.join(POSE_COLUMNS)})", path)
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise BevbuildError(
            f"poses file lacks column(s) {', '.join(missing)} (needs {','.join(POSE_COLUMNS)})",
            path,
        )
    columns = [header.index(c) for c in POSE_COLUMNS]
    values = np.zeros((len(rows) - 1, len(POSE_COLUMNS)))
    for i, row in enumerate(rows[1:]):
        if not row or all(not cell.strip() for cell in row):
            raise BevbuildError(f"line {i + 2} is empty", path)
        try:
            values[i] = [float(row[c]) for c in columns]
        except (ValueError, IndexError):
            shown = ",".join(row)[:80]
            raise BevbuildError(
                f"line {i + 2} is not {len(header)} numbers: {shown!r}", path
            ) from None
    if not np.all(np.isfinite(values)):
        bad = int(np.argwhere(~np.isfinite(values))[0, 0]) + 2
        raise BevbuildError(f"line {bad} holds a non-finite number", path)
    frames = values[:, 0]
    if np.any(frames != np.round(frames)) or np.any(frames < 0):
        bad = int(np.argmax((frames != np.round(frames)) | (frames < 0))) + 2
        raise BevbuildError(f"line {bad}: frame {frames[bad - 2]:g} is not a frame number", path)
    frames = frames.astype(np.int64)
    unique, first, counts = np.unique(frames, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = int(unique[np.argmax(counts > 1)])
        raise BevbuildError(f"frame {dup} is listed more than once", path)
    poses = right_handed_poses(*values[:, 2:].T)
    return {int(f): (float(values[i, 1]), poses[i]) for i, f in enumerate(frames)}


def _sensor_metadata(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BevbuildError(f"invalid JSON: {exc}", path) from None
    if not isinstance(data, dict):
        raise BevbuildError("expected a JSON object of sensor attributes", path)
    out = {}
    for key in (*CARLA_DEFAULTS, "mount_height_m"):
        if key in data:
            try:
                out[key] = float(data[key])  # blueprint attributes are often strings
            except (TypeError, ValueError):
                raise BevbuildError(f"{key} is not a number: {data[key]!r}", path) from None
            if not np.isfinite(out[key]) or (key != "lower_fov" and out[key] < 0):
                raise BevbuildError(f"{key} = {data[key]!r} is out of range", path)
    return out


def _norm(name: str) -> str:
    return name.lower().replace("_", "")


def _fields(columns: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """x, y, z, objidx, objtag (and t if given) from named columns, case/underscore-blind."""
    named = {_norm(k): v for k, v in columns.items()}
    need = ("x", "y", "z", "objidx", "objtag")
    missing = [n for n in need if n not in named]
    if missing:
        names = ", ".join(columns) or "none"
        raise BevbuildError(
            f"no {'/'.join(missing)} field (fields: {names}); CARLA's semantic LiDAR has "
            "x y z CosAngle ObjIdx ObjTag",
            path,
        )
    out = {n: named[n] for n in need}
    for name in TIME_FIELDS:
        if name in named:
            out["t"] = named[name]
            break
    return out


def _raw(buffer: np.ndarray, path: Path) -> dict[str, np.ndarray]:
    """The 24-byte records of a raw buffer, reinterpreted byte for byte."""
    if buffer.nbytes % CARLA_DTYPE.itemsize:
        raise BevbuildError(
            f"size {buffer.nbytes} bytes is not a multiple of 24 "
            "(float32 x, y, z, CosAngle, uint32 ObjIdx, ObjTag)",
            path,
        )
    table = np.ascontiguousarray(buffer).reshape(-1).view(np.uint8).view(CARLA_DTYPE)
    return {name: table[name] for name in CARLA_DTYPE.names}


def read_points(path: Path) -> dict[str, np.ndarray]:
    """The fields of one frame's point file (.ply, .npy or .bin)."""
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return _fields(read_ply(path), path)
    if suffix == ".bin":
        return _fields(_raw(np.fromfile(path, dtype=np.uint8), path), path)
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise BevbuildError(f"not a readable .npy file: {exc}", path) from None
    if not isinstance(array, np.ndarray):
        raise BevbuildError("expected one array, found an .npz archive", path)
    if array.dtype.names:
        columns = {name: array[name].reshape(-1) for name in array.dtype.names}
        if len(columns) == 6 and not {_norm(n) for n in columns} >= {"x", "y", "z", "objtag"}:
            columns = dict(zip(CARLA_DTYPE.names, columns.values(), strict=True))  # by position
        return _fields(columns, path)
    converted = (
        array.dtype.kind == "f"
        and array.ndim == 2
        and array.shape[1] == 6
        # An (N, 6) float32 view of the raw buffer keeps ObjIdx/ObjTag as bit patterns, and a real
        # tag read as a float32 bit pattern is a denormal (< 1e-38): a tag >= 1 means the array
        # holds converted values (as float64 arrays always do).
        and (array.dtype != np.float32 or bool(np.any(np.abs(array[:, 5]) >= 1.0)))
    )
    if converted:
        columns = dict(zip(CARLA_DTYPE.names, array.T, strict=True))
        for name in ("ObjIdx", "ObjTag"):
            col = columns[name]
            if np.any((col != np.round(col)) | (col < 0)):
                raise BevbuildError(f"{name} values are not non-negative integers", path)
            columns[name] = col.astype(np.uint32)
        return _fields(columns, path)
    if array.dtype.itemsize in (1, 4) and array.dtype.kind in "fiu":
        return _fields(_raw(array, path), path)
    raise BevbuildError(
        f"array of {array.dtype} {array.shape}: expected CARLA's raw buffer (24-byte records) or "
        "a structured array with fields x y z CosAngle ObjIdx ObjTag",
        path,
    )


class CarlaSequence(SequenceFolder):
    """Frames of one CARLA semantic-LiDAR recording, read one point file at a time."""

    format = "carla"
    taxonomy = "carla"  # labels_folder "": the labels are in the point files

    def __init__(self, src: str | Path):
        super().__init__(src)
        self.labelled = True
        folder = self.src / "lidar" if (self.src / "lidar").is_dir() else self.src
        self.frames, self.files = numbered_files(folder, POINT_SUFFIXES)
        if not self.files:
            raise BevbuildError(
                "no point files (<frame>.ply, .npy or .bin) here or in lidar/", folder
            )
        poses_path = self.src / "poses.csv"
        poses = read_poses_csv(poses_path)
        for frame, path in zip(self.frames.tolist(), self.files, strict=True):
            if frame not in poses:
                raise BevbuildError(
                    f"no row for frame {frame} ({path.name}): short poses file or mismatched "
                    "frame numbering",
                    poses_path,
                )
        extra = len(set(poses) - set(self.frames.tolist()))
        if extra:
            self.warnings.append(f"{poses_path}: {extra} row(s) without a point file (ignored)")
        self.times = np.array([poses[f][0] for f in self.frames.tolist()])
        self.poses = np.stack([poses[f][1] for f in self.frames.tolist()])

        # Per-point times from the files when they carry a `t` (or `time`) field, else the azimuth.
        self.time_field = "t" in read_points(self.files[0])
        self.metadata = _sensor_metadata(self.src / "sensor.json")
        attrs = {**CARLA_DEFAULTS, **self.metadata}
        rate = self.metadata.get("rotation_frequency")
        if rate is None:
            steps = np.diff(self.times)
            # A full sweep per frame needs rotation_frequency = the tick rate: use the frame rate.
            rate = (
                round(1.0 / float(np.median(steps)), 6)
                if len(steps) and np.median(steps) > 0
                else 10.0
            )
        if not rate > 0:
            raise BevbuildError("rotation_frequency must be > 0", self.src / "sensor.json")
        self.sensor = {
            "model": "CARLA semantic LiDAR (sensor.lidar.ray_cast_semantic)",
            "channels": int(attrs["channels"]),
            "vertical_fov_deg": [attrs["lower_fov"], attrs["upper_fov"]],
            "horizontal_fov_deg": attrs["horizontal_fov"],
            "azimuth_steps": max(1, round(attrs["points_per_second"] / rate / attrs["channels"])),
            "max_range_m": attrs["range"],
            "mount_height_m": self.metadata.get("mount_height_m"),
            "rate_hz": rate,
            # CARLA casts every ray of a sweep from one sensor pose: no motion distortion.
            "motion_compensated": True,
            "point_time": "field" if self.time_field else "azimuth",
            "metadata": "sensor.json" if self.metadata else "defaults",
        }
        if self.sensor["mount_height_m"] is None:
            self.sensor["mount_height_m"] = self._estimate_mount_height()

    def _estimate_mount_height(self, frames: int = 5) -> float:
        """Median depth of ground-tagged points within 20 m in the first frames that have some."""
        for i in range(min(frames, len(self))):
            f = self[i]
            near = np.hypot(f.xyz[:, 0], f.xyz[:, 1]) < 20.0
            ground = np.isin(f.label, GROUND_TAGS) & near
            if ground.sum() >= 20:
                self.sensor["mount_height_source"] = f"ground points of frame {f.frame}"
                return round(float(np.median(-f.xyz[ground, 2])), 3)
        self.sensor["mount_height_source"] = "default"
        return DEFAULT_MOUNT_HEIGHT_M

    def __len__(self) -> int:
        return len(self.files)

    def describe(self) -> dict:
        return {"labelled": True, "sensor_metadata": self.metadata}

    def __getitem__(self, i: int) -> SourceFrame:
        path = self.files[i]
        fields = read_points(path)
        xyz = np.stack([fields["x"], -fields["y"], fields["z"]], axis=1).astype(np.float32)
        check_finite(xyz, path)
        if self.time_field:
            if "t" not in fields:
                raise BevbuildError(f"no t field, unlike {self.files[0].name}", path)
            t = np.asarray(fields["t"], dtype=np.float32).reshape(len(xyz))
        else:
            t = sweep_time(xyz, self.sensor["rate_hz"])
        return SourceFrame(
            frame=int(self.frames[i]),
            timestamp=float(self.times[i]),
            pose=self.poses[i],
            xyz=xyz,
            t=t,
            instance=np.asarray(fields["objidx"], dtype=np.uint32),
            label=np.asarray(fields["objtag"], dtype=np.int64),
            label_file=path,
        )
