"""Pedestrians walking back and forth along the sidewalks (deterministic for a seed)."""

from __future__ import annotations

import numpy as np

from .lanes import lane_points
from .layout import RoadLayout

PEDESTRIAN_INSTANCE0 = 2_000_000  # instance ids of pedestrians start here


class Pedestrians:
    """People walking to and fro along sidewalk paths (polylines of equal vertex count)."""

    def __init__(self, layout: RoadLayout, rng: np.random.Generator):
        paths, lengths = [], []
        m = 24
        for e in layout.edges:
            if e.kind != "curb" or e.s1 - e.s0 < 20:
                continue
            for _ in range(int(rng.poisson((e.s1 - e.s0) / 30.0))):
                length = float(min(e.s1 - e.s0 - 2, rng.uniform(15, 50)))
                s0 = float(rng.uniform(e.s0 + 1, e.s1 - 1 - length))
                d = float(rng.uniform(0.6, max(0.7, layout.sidewalk_width - 0.6)))
                s = np.linspace(s0, s0 + length, m)
                xy, _ = lane_points(e.lane, s, e.side * (e.offset + d))
                paths.append(xy)
                lengths.append(float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()))
        k = len(paths)
        self.paths = np.array(paths).reshape(k, m, 2)
        self.length = np.array(lengths)
        self.phase = rng.uniform(0, 2, k)  # position in the to-and-fro cycle, in path lengths
        self.speed = rng.uniform(1.1, 1.6, k)
        self.center = self.paths.mean(1) if k else np.zeros((0, 2))
        self.extent = (
            np.linalg.norm(self.paths - self.center[:, None], axis=2).max(1) if k else np.zeros(0)
        )
        self.instance = PEDESTRIAN_INSTANCE0 + np.arange(k, dtype=np.uint32)

    def near(self, point: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the pedestrians whose path comes within `radius` of a point."""
        if not len(self.length):
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.linalg.norm(self.center - point, axis=1) < radius + self.extent)

    def at(self, times: np.ndarray, sel: np.ndarray):
        """(x, y, yaw), each (S, len(sel)), of pedestrians `sel` at S times."""
        times = np.asarray(times, dtype=np.float64)[:, None]
        cycle = (self.phase[sel] + self.speed[sel] * times / self.length[sel]) % 2.0
        u = np.where(cycle < 1, cycle, 2 - cycle)  # 0..1 along the path, to and fro
        m = self.paths.shape[1]
        f = u * (m - 1)
        i = np.minimum(f.astype(np.int64), m - 2)
        w = (f - i)[..., None]
        p0, p1 = self.paths[sel[None, :], i], self.paths[sel[None, :], i + 1]
        xy = p0 + w * (p1 - p0)
        d = (p1 - p0) * np.where(cycle < 1, 1.0, -1.0)[..., None]
        return xy[..., 0], xy[..., 1], np.arctan2(d[..., 1], d[..., 0])
