"""Sensor facts a log may or may not state in its meta.json, with the estimate or default
used where it does not: mount height, maximum range, sweep period, whether to deskew."""

from __future__ import annotations

import numpy as np


def mount_height(meta: dict, first_xyz: np.ndarray | None) -> float:
    """Sensor height above the ground: meta.json's sensor.mount_height_m, else estimated from
    the first sweep as minus the 5th percentile of z within 3-20 m horizontal range."""
    value = (meta.get("sensor") or {}).get("mount_height_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 1.73
    r = np.hypot(first_xyz[:, 0], first_xyz[:, 1])
    z = first_xyz[(r > 3) & (r < 20), 2]
    return float(-np.percentile(z, 5)) if len(z) else 1.73


def sweep_period(meta: dict, timestamps: np.ndarray) -> float:
    """Seconds per sweep: the median timestamp step, else 1 / sensor.rate_hz, else 0.1."""
    steps = np.diff(timestamps)
    steps = steps[steps > 0]
    if len(steps):
        return float(np.median(steps))
    return 1.0 / float((meta.get("sensor") or {}).get("rate_hz") or 10.0)


def needs_deskew(meta: dict, setting: bool | None) -> bool:
    """The recipe's `deskew`, or (unset) whether the log says its sweeps are raw."""
    if setting is not None:
        return bool(setting)
    return (meta.get("sensor") or {}).get("motion_compensated") is False


def max_range(meta: dict, first_xyz: np.ndarray | None) -> float:
    value = (meta.get("sensor") or {}).get("max_range_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 80.0
    return float(np.linalg.norm(first_xyz, axis=1).max())
