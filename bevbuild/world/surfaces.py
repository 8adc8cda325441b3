"""The surfaces of the static world: roads, markings and terrain. They follow the ground height
model: terrain sits 5 cm below the road so the road always wins the ray, markings 1 cm above
it, sidewalks on 15 cm curbs.
"""

from __future__ import annotations

import math

import numpy as np

from ..carla_tags import ROAD, ROAD_MARKING, TERRAIN
from .builder import WorldBuilder
from .lane_strips import lane_step, surface_strip
from .lanes import LineType
from .mesh import grid_triangles

TERRAIN_DROP = 0.05  # terrain below the road surface
MARKING_LIFT = 0.01
CURB_HEIGHT = 0.15
MARKING_WIDTH = {LineType.STRIPED: 0.12, LineType.CONTINUOUS: 0.12, LineType.CONTINUOUS_LINE: 0.15}


def road_surfaces(wb: WorldBuilder) -> None:
    g, mb = wb.ground, wb.mb
    for _, lane in wb.lanes:
        s = wb.clip_s(lane)
        if s is None:
            continue
        half = lane.width / 2 + 0.05  # overlap the neighbour lane: no cracks on curves
        mb.add(*surface_strip(g, lane, s, -half, half), ROAD)
        wb.mark_lane(lane, s, -half, half)
    for lane, s0, s1, lat0, lat1 in wb.layout.strips:
        s = wb.clip_s(lane, s0, s1)
        if s is None:
            continue
        mb.add(*surface_strip(g, lane, s, lat0, lat1), ROAD)
        wb.mark_lane(lane, s, lat0, lat1)
    for it in wb.layout.intersections:
        x0, x1 = it.center[0] - it.ext["W"], it.center[0] + it.ext["E"]
        y0, y1 = it.center[1] - it.ext["S"], it.center[1] + it.ext["N"]
        patch(wb, x0, y0, x1, y1, 0.0, ROAD)
        xx, yy = np.meshgrid(np.arange(x0, x1, 0.5), np.arange(y0, y1, 0.5))
        wb.occ.mark(xx, yy)


def patch(wb: WorldBuilder, x0, y0, x1, y1, lift, label, step=4.0) -> None:
    """A flat-topped patch over [x0, x1] x [y0, y1], following the ground."""
    xs = np.linspace(x0, x1, max(2, int((x1 - x0) / step) + 2))
    ys = np.linspace(y0, y1, max(2, int((y1 - y0) / step) + 2))
    xx, yy = np.meshgrid(xs, ys)
    zz = wb.ground.height(xx, yy) + lift
    wb.mb.add(np.stack([xx, yy, zz], -1), grid_triangles(len(ys), len(xs)), label)


def markings(wb: WorldBuilder) -> None:
    g, mb = wb.ground, wb.mb
    dash, gap = wb.layout.dash
    for index, lane in wb.lanes:
        if index in wb.layout.no_markings:
            continue
        for side, kind in enumerate(lane.line_types[:2]):
            if kind == LineType.NONE:
                continue
            lat = (side - 0.5) * lane.width
            half = MARKING_WIDTH.get(kind, 0.12) / 2
            if kind == LineType.STRIPED:
                starts = np.arange(0.0, lane.length - dash, dash + gap)
                if not len(starts):
                    continue
                m = max(2, int(math.ceil(dash / lane_step(lane))) + 1)
                s = starts[:, None] + np.linspace(0, dash, m)[None]
                s = wb.keep_inside(lane, s)
                if s is None:
                    continue
            else:
                s = wb.clip_s(lane)
                if s is None:
                    continue
            mb.add(*surface_strip(g, lane, s, lat - half, lat + half, MARKING_LIFT), ROAD_MARKING)


def terrain(wb: WorldBuilder) -> None:
    """Terrain over the world, 5 cm under the roads, following `wb.ground` (on highways the
    embankments): a 4 m grid, 1 m cells where the land is not smooth (`rough`: the
    embankments' slopes); cells far from every road are left out."""
    x0, y0, x1, y1 = wb.layout.extent
    step = 4.0
    xs = np.arange(x0, x1 + step, step)
    ys = np.arange(y0, y1 + step, step)
    xx, yy = np.meshgrid(xs, ys)
    zz = wb.ground.height(xx, yy) - TERRAIN_DROP
    tri = grid_triangles(len(ys), len(xs))
    # keep quads within reach of the roads (the sensor never sees further)
    from scipy.ndimage import distance_transform_edt

    coarse = wb.coarse_roads(step)
    dist = distance_transform_edt(~coarse) * step
    keep_cell = dist[:-1, :-1] < 150.0
    # a cell is rough where any of it is: within half its diagonal of its centre
    centre_x, centre_y = xx[:-1, :-1] + step / 2, yy[:-1, :-1] + step / 2
    fine = keep_cell & wb.ground.rough(centre_x, centre_y, margin=step / math.sqrt(2) + 0.1)
    coarse_cell = (keep_cell & ~fine).reshape(-1)
    keep = np.concatenate([coarse_cell, coarse_cell])
    wb.mb.add(np.stack([xx, yy, zz], -1), tri[keep], TERRAIN)
    if fine.any():
        _fine_terrain(wb, xs, ys, fine, step)


def _fine_terrain(wb: WorldBuilder, xs, ys, cells, step, parts=4) -> None:
    """The grid cells `cells` ((ny-1, nx-1) bool) as `parts` x `parts` cells each. Their outer
    edges meet coarse cells only where the land is smooth (not `rough`): no visible cracks."""
    i, j = np.nonzero(cells)
    u = np.linspace(0.0, step, parts + 1)
    gx = xs[j][:, None, None] + u[None, None, :]  # (K, parts+1, parts+1): rows along y
    gy = ys[i][:, None, None] + u[None, :, None]
    gx, gy = np.broadcast_arrays(gx, gy)
    gz = wb.ground.height(gx, gy) - TERRAIN_DROP
    n = (parts + 1) ** 2
    tri = grid_triangles(parts + 1, parts + 1)
    tri = (tri[None] + n * np.arange(len(i))[:, None, None]).reshape(-1, 3)
    wb.mb.add(np.stack([gx, gy, gz], -1), tri, TERRAIN)
