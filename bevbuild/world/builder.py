"""The state while the static world is built: the layout, the ground, the mesh so far, the
occupancy raster (`Occupancy`: what is taken, to keep objects apart and off the roads), the
lanes inside the world, one random stream per purpose, and the questions every dressing asks
(samples of a lane inside the world, points beyond an edge, whether a point is off the roads).
"""

from __future__ import annotations

import math

import numpy as np

from .ground import Ground
from .lane_strips import lane_step, samples
from .lanes import lane_points
from .layout import Edge, RoadLayout
from .mesh import MeshBuilder


class WorldBuilder:
    """The static mesh of a layout while it is built (`sequence.build_static_world`)."""

    def __init__(self, layout: RoadLayout, ground: Ground, seed: int):
        self.layout = layout
        self.ground = ground
        self.seed = seed
        self.mb = MeshBuilder()
        ext = layout.extent
        area = (ext[2] - ext[0]) * (ext[3] - ext[1])
        self.occ = Occupancy(ext, max(0.5, math.sqrt(area / 6e6)))
        self.lanes = [(i, lane) for i, lane in layout.lanes() if self._inside(lane)]
        self.road_grid: np.ndarray | None = None  # the roads alone, before any object

    def rng(self, tag: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 0x5C, tag])

    def _inside(self, lane) -> bool:
        x0, y0, x1, y1 = self.layout.extent
        xy, _ = lane_points(lane, np.linspace(0, lane.length, 9))
        return bool(((xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)).any())

    def clip_s(self, lane, s0=0.0, s1=None, margin=0.0):
        """s samples of a lane inside the world extent (None when none)."""
        s1 = lane.length if s1 is None else s1
        s = samples(s0, s1, lane_step(lane))
        xy, _ = lane_points(lane, s)
        x0, y0, x1, y1 = self.layout.extent
        ok = (xy[:, 0] > x0 + margin) & (xy[:, 0] < x1 - margin)
        ok &= (xy[:, 1] > y0 + margin) & (xy[:, 1] < y1 - margin)
        if ok.sum() < 2:
            return None
        idx = np.flatnonzero(ok)
        return s[idx[0] : idx[-1] + 1]

    def keep_inside(self, lane, s):
        xy, _ = lane_points(lane, s[:, 0])
        x0, y0, x1, y1 = self.layout.extent
        ok = (xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)
        return s[ok] if ok.any() else None

    def mark_lane(self, lane, s, lat0, lat1) -> None:
        ss = np.arange(s[0], s[-1], self.occ.res)
        lats = np.linspace(lat0, lat1, max(2, int(abs(lat1 - lat0) / self.occ.res) + 2))
        xy, _ = lane_points(lane, ss[:, None], lats[None, :])
        self.occ.mark(xy[..., 0], xy[..., 1])

    def coarse_roads(self, step: float) -> np.ndarray:
        occ = self.occ
        f = max(1, int(round(step / occ.res)))
        h, w = occ.grid.shape
        x0, y0, x1, y1 = self.layout.extent
        nx = len(np.arange(x0, x1 + step, step))
        ny = len(np.arange(y0, y1 + step, step))
        pad = np.zeros((ny * f, nx * f), dtype=bool)
        pad[: min(h, ny * f), : min(w, nx * f)] = occ.grid[: ny * f, : nx * f]
        return pad.reshape(ny, f, nx, f).any(axis=(1, 3))

    def edge_points(self, edge: Edge, s, d):
        """Positions d metres outward of an edge at s, and the lane heading there."""
        xy, h = lane_points(edge.lane, s, edge.side * (edge.offset + np.asarray(d)))
        return xy, h

    def off_road(self, xy: np.ndarray) -> np.ndarray:
        """(...) bool: points (..., 2) on no road (outside the world counts as off road)."""
        i, j, ok = self.occ.index(xy[..., 0], xy[..., 1])
        out = np.ones(i.shape, dtype=bool)
        out[ok] = ~self.road_grid[i[ok], j[ok]]
        return out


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
