"""One sweep as a fine world map: its points deskewed (if asked), filtered by height and by
class (or by similarity to `dynamic`), moved into the world frame by the sweep's pose."""

from __future__ import annotations

import numpy as np

from ..taxonomy import rows_of
from .bev import FineMap
from .jobs import SweepFilter
from .odometry import deskew_points


def sweep_map(
    frame, pose: np.ndarray, points: SweepFilter, fine: float, delta: np.ndarray | None = None
) -> FineMap:
    """One sweep's (a logs.Frame) points that `points` keeps as a fine world map of cell
    `fine` (m), deskewed by `delta` (the motion over the sweep) if given."""
    xyz = frame.xyz
    if delta is not None and len(xyz):
        xyz = deskew_points(xyz, frame.t, delta, points.period_s)
    keep = xyz[:, 2] + points.mount_height <= points.max_height
    label = emb = None
    if points.mode == "counts":
        lookup = points.lookup
        rows = rows_of(lookup, frame.label)
        keep &= rows >= 0
        keep[keep] = np.asarray(points.keep)[rows[keep]]
        label = rows[keep]
    else:
        e = frame.embedding[keep].astype(np.float32)
        norm = np.linalg.norm(e, axis=1)
        e = np.divide(e, norm[:, None], out=np.zeros_like(e), where=norm[:, None] > 0)
        if points.tau is not None:
            static = e @ np.asarray(points.dynamic, np.float32) <= points.tau
            static &= norm > 0
        else:
            static = norm > 0
        keep[keep] = static
        emb = e[static]
    # (np.compress: the rows of xyz[keep], in a fifth of its time)
    world = np.compress(keep, xyz, axis=0).astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return FineMap.from_points(world[:, :2], fine, label=label, emb=emb)
