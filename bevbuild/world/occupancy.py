"""A 2D raster of what is taken (roads, objects), to keep the objects of the static world apart
and off the roads.
"""

from __future__ import annotations

import math

import numpy as np


class Occupancy:
    """A 2D raster of what is taken (roads, objects), to keep objects apart."""

    def __init__(self, extent, resolution: float):
        self.x0, self.y0 = extent[0], extent[1]
        self.res = resolution
        self.w = int(math.ceil((extent[2] - extent[0]) / resolution)) + 1
        self.h = int(math.ceil((extent[3] - extent[1]) / resolution)) + 1
        self.grid = np.zeros((self.h, self.w), dtype=bool)

    def index(self, x, y):
        """Raster rows, columns and whether each point is inside the raster."""
        j = np.floor((np.asarray(x) - self.x0) / self.res).astype(np.int64)
        i = np.floor((np.asarray(y) - self.y0) / self.res).astype(np.int64)
        inside = (i >= 0) & (i < self.h) & (j >= 0) & (j < self.w)
        return i, j, inside

    def mark(self, x, y) -> None:
        i, j, ok = self.index(x, y)
        self.grid[i[ok], j[ok]] = True

    def any(self, x, y) -> bool:
        """True when any point is taken or outside the world."""
        i, j, ok = self.index(x, y)
        return bool((~ok).any() or self.grid[i[ok], j[ok]].any())

    def taken(self, x, y) -> np.ndarray:
        i, j, ok = self.index(x, y)
        out = np.ones(np.shape(x), dtype=bool)
        out[ok] = self.grid[i[ok], j[ok]]
        return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where mask is True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def rect_points(cx, cy, length, width, yaw, step=1.0):
    """Points over a rectangle (a footprint), at most `step` apart."""
    u = np.linspace(-0.5, 0.5, max(2, int(length / step) + 2)) * length
    v = np.linspace(-0.5, 0.5, max(2, int(width / step) + 2)) * width
    uu, vv = np.meshgrid(u, v)
    c, s = math.cos(yaw), math.sin(yaw)
    return cx + c * uu - s * vv, cy + s * uu + c * vv
