"""Outside towns: what stands beyond a road edge (a verge), the road edges of a network that has
no dressing hints, and the suburban dressing of highway-env's compact scenarios.
"""

from __future__ import annotations

import numpy as np

from ..carla_tags import BUILDING, FENCE, WALL
from .builder import WorldBuilder, runs
from .furniture import (
    buildings_along,
    bushes,
    place_box,
    scatter_trees,
    signs,
    street_lights,
    trees,
    vertical_run,
)
from .lanes import lane_points
from .layout import Edge


def verge(wb: WorldBuilder, e: Edge, rng, start: float, base: float = 0.0) -> None:
    """Bushes, trees, a fence or noise wall, signs and the odd building beyond an edge;
    fences and walls from `base` above the ground (below 0: into the terrain)."""
    length = e.s1 - e.s0
    s = np.sort(rng.uniform(e.s0, e.s1, int(length / 4)))
    xy, _ = wb.edge_points(e, s, start + rng.uniform(0.5, 6, len(s)))
    bushes(wb, xy[:, 0], xy[:, 1], rng)
    s = np.sort(rng.uniform(e.s0, e.s1, int(length / 6)))
    xy, _ = wb.edge_points(e, s, start + rng.uniform(6, 30, len(s)))
    trees(wb, xy[:, 0], xy[:, 1], rng, scale=float(rng.uniform(1.0, 1.4)))
    if length > 60:
        pieces = np.arange(e.s0, e.s1, 150.0)
        for a in pieces:
            b = min(a + 150.0, e.s1)
            kind = rng.random()
            if kind < 0.25:  # a noise barrier: panels between H-beams every 4 m
                height = float(rng.uniform(3.0, 4.5))
                post = (0.25, -0.25)  # the beams stand proud on the road side
                vertical_run(wb, e, start + 1.0, base, height, WALL, 4.0, a, b, post)
            elif kind < 0.75:
                vertical_run(wb, e, start + rng.uniform(8, 16), base, 1.8, FENCE, 3.0, a, b)
    s = np.arange(e.s0 + rng.uniform(20, 120), e.s1 - 5, rng.uniform(150, 300))
    xy, h = wb.edge_points(e, s, start + 0.5)
    signs(wb, xy[:, 0], xy[:, 1], h, rng, height=3.0)
    s = np.arange(e.s0 + rng.uniform(0, 60), e.s1 - 10, rng.uniform(60, 160))
    for sk in s:
        if rng.random() < 0.5:
            continue
        d = float(rng.uniform(25, 60))
        (cx, cy), yaw = wb.edge_points(e, float(sk), d)
        size = rng.uniform(8, 18, 2)
        z0 = float(wb.ground.footing(cx, cy, float(np.hypot(*size)) / 2)) - 0.6
        place_box(
            wb, cx, cy, size[0], size[1], float(yaw), z0, z0 + float(rng.uniform(4, 10)), BUILDING
        )


def dress_open_land(wb: WorldBuilder) -> None:
    """Suburban dressing for highway-env's compact scenarios."""
    rng = wb.rng(3)
    for e in wb.layout.edges:
        length = e.s1 - e.s0
        if length < 6:
            continue
        s = np.arange(e.s0 + rng.uniform(0, 10), e.s1, rng.uniform(25, 40))
        xy, h = wb.edge_points(e, s, 1.2)
        street_lights(wb, xy[:, 0], xy[:, 1], h - e.side * np.pi / 2, 7.5)
        verge(wb, e, rng, start=2.5)
        if length > 30:
            buildings_along(wb, e, float(rng.uniform(12, 25)), rng)
    scatter_trees(wb, 3.0, rng, near=120.0)


def verge_edges(wb: WorldBuilder) -> list[Edge]:
    """Road boundaries of a network without dressing hints: lane sides whose outside is
    not road, found on the occupancy raster (which then holds only the roads)."""
    out = []
    for _, lane in wb.lanes:
        s = wb.clip_s(lane)
        if s is None:
            continue
        for side in (-1, 1):
            probe = side * (lane.width / 2 + 0.9)
            xy, _ = lane_points(lane, s, probe)
            free = ~wb.occ.taken(xy[:, 0], xy[:, 1])
            for a, b in runs(free):
                if s[b - 1] - s[a] > 4:
                    out.append(
                        Edge(lane, float(s[a]), float(s[b - 1]), side, lane.width / 2, "verge")
                    )
    return out
