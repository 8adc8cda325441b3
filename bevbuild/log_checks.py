"""The checks of a `bevbuild-log/1` sequence, shared by `bevbuild validate` (every problem, one
line each) and every stage that reads a log (LogReader: the first problem is a BevbuildError).

Each check is vectorised over the frames (frames.parquet) or over one frame's points, so a
stage can run them while it streams at no noticeable cost. Messages carry no path: the caller
names the file.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

# sensor facts the stages read as numbers: when present they must be finite and positive
SENSOR_NUMBERS = ("mount_height_m", "max_range_m", "rate_hz")
POINT_COLUMNS = ("x", "y", "z", "t")


def meta_problems(meta: dict) -> list[str]:
    """What is wrong with meta.json's keys and types (the format tag is checked on reading)."""
    problems = []
    for key in ("sequence", "source", "taxonomy", "sensor"):
        if key not in meta:
            problems.append(f"missing key {key!r}")
    for key in ("sequence", "source", "taxonomy"):
        if key in meta and not isinstance(meta[key], str):
            problems.append(f"key {key!r} is {type(meta[key]).__name__}, not a string")
    sensor = meta.get("sensor", {})
    if not isinstance(sensor, dict):
        problems.append(f"key 'sensor' is {type(sensor).__name__}, not an object of sensor facts")
        sensor = {}
    for key in SENSOR_NUMBERS:
        value = sensor.get(key)
        if value is None:
            continue
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value <= 0
        ):
            problems.append(f"key 'sensor.{key}' is {value!r}, not a finite positive number")
    flag = sensor.get("motion_compensated")
    if flag is not None and not isinstance(flag, bool):
        problems.append(f"key 'sensor.motion_compensated' is {flag!r}, not true or false")
    dim = meta.get("embedding_dim")
    if dim is not None and (isinstance(dim, bool) or not isinstance(dim, int) or dim <= 0):
        problems.append(f"key 'embedding_dim' is {dim!r}, not a positive integer or null")
    return problems


def order_problem(frame_ids: np.ndarray) -> str | None:
    """Frames must increase strictly (sorted, no duplicates)."""
    steps = np.diff(frame_ids)
    if len(steps) and np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        return f"frames not sorted and unique: frame {frame_ids[k + 1]} after {frame_ids[k]}"
    return None


def timestamp_problem(timestamps: np.ndarray) -> str | None:
    bad = ~np.isfinite(timestamps)
    if bad.any():
        return f"non-finite timestamp ({int(bad.sum())} frame(s))"
    return None


def pose_faults(poses: np.ndarray) -> list[tuple[int, str]]:
    """(index, what) of every (N, 4, 4) pose that is not a rigid transform: not finite, last
    row not [0, 0, 0, 1], or rotation not orthonormal with determinant 1 (NaN poses count as
    not finite: mask the unknown ones out first)."""
    if not len(poses):
        return []
    finite = np.isfinite(poses).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], poses, np.eye(4))
    last_ok = np.all(np.abs(safe[:, 3] - [0, 0, 0, 1]) <= 1e-6, axis=1)
    r = safe[:, :3, :3]
    ortho = np.all(np.abs(r @ r.transpose(0, 2, 1) - np.eye(3)) <= 1e-4, axis=(1, 2))
    ortho &= np.abs(np.linalg.det(r) - 1) <= 1e-4
    out = []
    for i in np.flatnonzero(~(finite & last_ok & ortho)):
        if not finite[i]:
            out.append((int(i), "pose not finite"))
        elif not last_ok[i]:
            out.append((int(i), "pose last row is not [0, 0, 0, 1]"))
        else:
            out.append((int(i), "pose rotation is not orthonormal with determinant 1"))
    return out


def pose_problems(frame_ids: np.ndarray, poses: np.ndarray, known: np.ndarray) -> list[str]:
    """One line per frame whose known pose is not rigid (`known` (N,) marks the frames that
    have a pose: null ones are unknown, not wrong)."""
    index = np.flatnonzero(known)
    return [f"frame {frame_ids[index[i]]}: {what}" for i, what in pose_faults(poses[index])]


def point_problem(frame: int, columns: dict[str, np.ndarray]) -> str | None:
    """The first of x, y, z, t with a NaN or infinite value in this frame."""
    for name in POINT_COLUMNS:
        values = columns.get(name)
        if values is not None and not np.isfinite(values).all():
            return f"frame {frame}: non-finite {name} coordinate"
    return None


def label_problem(
    frame: int, labels: np.ndarray, known: Callable[[np.ndarray], np.ndarray]
) -> str | None:
    unknown = ~known(labels)
    if unknown.any():
        return f"frame {frame}: label {int(labels[unknown][0])} not in the taxonomy"
    return None
