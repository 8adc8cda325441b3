"""A highway's dressing: median barrier or rails, guard rails along the shoulders, delineators,
marker signs, lights, sign gantries and overpasses, and the verges.
"""

from __future__ import annotations

import math

import numpy as np

from ..carla_tags import BRIDGE, GUARD_RAIL, POLE, TRAFFIC_SIGN, WALL
from .builder import WorldBuilder
from .furniture import poles, scatter_trees, signs, street_lights, vertical_run
from .layout import Edge
from .primitives import boxes
from .verges import verge


def dress_highway(wb: WorldBuilder) -> None:
    """Median barrier or rails with lights, W-beam guard rails on 2 m posts along the
    shoulders, delineator posts every 50 m, marker signs every 100 m, lights along the
    verges where the median has none, sign gantries and overpasses every 0.5-1 km, and the
    verges (`_verge`)."""
    lay = wb.layout
    rng = wb.rng(2)
    edges = [e for e in lay.edges if e.kind in ("shoulder", "verge")]
    median_lights = bool(rng.random() < 0.7)
    for e in [e for e in lay.edges if e.kind == "median"]:
        if lay.median_wall:
            vertical_run(wb, e, 0.0, 0.0, 0.9, WALL, off_road=False)
        else:
            for d in (-0.7, 0.7):  # posts on the median side of each beam
                post = (0.15, -d / 3.5)
                vertical_run(wb, e, d, 0.5, 0.81, GUARD_RAIL, 2.0, post=post, off_road=False)
        s = wb.clip_s(e.lane, e.s0, e.s1)
        if s is not None and median_lights:
            ps = np.arange(s[0] + 10, s[-1], 48.0)
            xy, h = wb.edge_points(e, ps, 0.0)
            for side in (1, -1):
                street_lights(wb, xy[:, 0], xy[:, 1], h + side * np.pi / 2, 10.0)
    for e in edges:
        length = e.s1 - e.s0
        if length < 10:
            continue
        rail_d = 0.6 if e.kind == "shoulder" else 0.9
        vertical_run(wb, e, rail_d, 0.5, 0.81, GUARD_RAIL, 2.0, post=(0.15, 0.2))
        _roadside(wb, e, rng, rail_d, lights=not median_lights)
        verge(wb, e, rng, start=rail_d + 1.5)
    _spans(wb, rng)
    scatter_trees(wb, 1.5, rng, near=110.0)


def _roadside(wb: WorldBuilder, e: Edge, rng, rail_d: float, lights: bool) -> None:
    """Behind a shoulder's rail: delineator posts (50 m), marker signs (100 m), lights."""
    s = wb.clip_s(e.lane, e.s0, e.s1)
    if s is None:
        return
    phase = float(rng.uniform(0, 50))
    xy, _ = _off_road_points(wb, e, np.arange(s[0] + phase, s[-1], 50.0), rail_d + 0.4)
    poles(wb, xy[:, 0], xy[:, 1], 1.0, radius=0.08)
    ps = np.arange(s[0] + phase + 25, s[-1], 100.0)
    xy, h = _off_road_points(wb, e, ps, rail_d + 0.6)
    signs(wb, xy[:, 0], xy[:, 1], h, rng, height=1.3)
    if lights:
        ps = np.arange(s[0] + float(rng.uniform(0, 40)), s[-1], float(rng.uniform(38, 55)))
        xy, h = _off_road_points(wb, e, ps, rail_d + 1.2)
        street_lights(wb, xy[:, 0], xy[:, 1], h - e.side * np.pi / 2, 10.0)


def _off_road_points(wb: WorldBuilder, e: Edge, s, d):
    """edge_points, less those on a road."""
    xy, h = wb.edge_points(e, s, d)
    keep = wb.off_road(xy)
    return xy[keep], np.asarray(h)[keep]


def _spans(wb: WorldBuilder, rng) -> None:
    """Sign gantries (legs beside both carriageways and in the median, a beam with boards
    over the lanes) and overpasses (a deck on abutments and a median pier), one every
    500-1000 m along the median."""
    for e in [e for e in wb.layout.edges if e.kind == "median"]:
        s = wb.clip_s(e.lane, e.s0, e.s1)
        if s is None:
            continue
        at = float(s[0] + rng.uniform(150, 500))
        while at < s[-1] - 20:
            _span(wb, e, at, rng)
            at += float(rng.uniform(500, 1000))


def _span(wb: WorldBuilder, e: Edge, at: float, rng) -> None:
    # median centre to 2 m beyond the rails: half the median, three lanes, the shoulder
    half = e.offset + 2.5 * e.lane.width + 2.5 + 2.0
    (cx, cy), h = wb.edge_points(e, at, 0.0)
    across = float(h) + e.side * np.pi / 2  # from the forward carriageway to the other
    ux, uy = math.cos(across), math.sin(across)
    z = float(wb.ground.height(cx, cy))
    inst = wb.mb.new_instances(1)
    if rng.random() < 0.6:  # a gantry
        d = np.array([-half, 0.0, half])
        v, t, _ = boxes(cx + d * ux, cy + d * uy, z - 0.2, z + 7.6, 0.5, 0.5, h)
        wb.mb.add(v, t, POLE, inst)
        v, t, _ = boxes(cx, cy, z + 6.8, z + 7.6, 2 * half + 0.5, 0.6, across)
        wb.mb.add(v, t, POLE, inst)
        for side in (-1, 1):
            c = side * half / 2
            v, t, _ = boxes(cx + c * ux, cy + c * uy, z + 5.0, z + 7.4, 0.15, 9.0, h)
            wb.mb.add(v, t, TRAFFIC_SIGN, inst)
    else:  # an overpass: abutments beyond both verges, a median pier, the deck
        d = np.array([-half - 2.0, half + 2.0])
        v, t, _ = boxes(cx + d * ux, cy + d * uy, z - 0.5, z + 6.0, 14.0, 1.5, h)
        wb.mb.add(v, t, BRIDGE, inst)
        v, t, _ = boxes(cx, cy, z - 0.2, z + 5.6, 3.0, 1.2, h)
        wb.mb.add(v, t, BRIDGE, inst)
        v, t, _ = boxes(cx, cy, z + 5.6, z + 6.9, 2 * half + 30.0, 12.0, across)
        wb.mb.add(v, t, BRIDGE, inst)
    wb.occ.mark(cx + np.array([-half, half]) * ux, cy + np.array([-half, half]) * uy)
