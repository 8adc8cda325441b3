"""A highway's dressing: the embankments beside it (`ground.Embankments`), kerbs along the
shoulders, median barrier or rails, guard rails along the shoulders, delineators, marker signs,
lights, sign gantries and overpasses, and the verges.
"""

from __future__ import annotations

import math

import numpy as np

from ..carla_tags import BRIDGE, GUARD_RAIL, POLE, SIDEWALK, TRAFFIC_SIGN, WALL
from .builder import WorldBuilder, rect_points
from .furniture import bushes, poles, scatter_trees, signs, street_lights, trees, vertical_run
from .ground import MAX_HEIGHT_M, VERGE_M, Embankments
from .layout import Edge
from .mesh import boxes
from .surfaces import TERRAIN_DROP
from .verges import verge

# a highway kerb: tagged sidewalk, as CARLA's sidewalk includes "a possibly delimiting curb"
# and the towns' curb faces are (docs/world.md)
KERB_HEIGHT = 0.12
KERB_WIDTH = 0.25


def dress_highway(wb: WorldBuilder) -> None:
    """The embankments first (from here on `wb.ground` is the land with its cuts and fills,
    level with the road out to the verge), then kerbs along the outer edges, median barrier
    or rails with lights, W-beam guard rails on 2 m posts along the shoulders, delineator
    posts every 50 m, marker signs every 100 m, lights along the verges where the median has
    none, the verges (`verge`) and shrubs on the slopes, and sign gantries and overpasses
    every 0.5-1 km."""
    lay = wb.layout
    rng = wb.rng(2)
    spans = _span_sites(wb, wb.rng(5))
    overpasses = [wb.edge_points(e, at, 0.0)[0] for e, at, gantry in spans if not gantry]
    origin = (wb.occ.x0, wb.occ.y0)
    wb.ground = Embankments(wb.ground, wb.road_grid, origin, wb.occ.res, wb.rng(4), overpasses)
    edges = [e for e in lay.edges if e.kind in ("shoulder", "verge")]
    planting = wb.rng(6)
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
        # the kerb: both faces (from below the terrain), its top and ends
        z0 = -TERRAIN_DROP - 0.02
        vertical_run(wb, e, KERB_WIDTH / 2, z0, KERB_HEIGHT, SIDEWALK, thickness=KERB_WIDTH)
        rail_d = 0.6 if e.kind == "shoulder" else 0.9
        vertical_run(wb, e, rail_d, 0.5, 0.81, GUARD_RAIL, 2.0, post=(0.15, 0.2))
        _roadside(wb, e, rng, rail_d, lights=not median_lights)
        verge(wb, e, rng, start=rail_d + 1.5, base=-0.1)  # walls into the terrain
        _slope_planting(wb, e, planting)
    for site in spans:
        _span(wb, *site)
    scatter_trees(wb, 1.5, rng, near=110.0)


def _slope_planting(wb: WorldBuilder, e: Edge, rng, every_m: float = 1.0) -> None:
    """Shrubs and small trees on the embankments' slopes (as they are planted against
    erosion): one try every `every_m` metres along the edge, at a random distance up the
    slope, kept where the land is a slope (0.3 m above its foot, 0.2 m below its top)."""
    emb: Embankments = wb.ground
    k = int((e.s1 - e.s0) / every_m)
    s = np.sort(rng.uniform(e.s0, e.s1, k))
    d = VERGE_M + rng.uniform(0.0, MAX_HEIGHT_M * emb.run, k)
    xy, _ = wb.edge_points(e, s, d)
    rise = np.abs(emb.offset(xy[:, 0], xy[:, 1]))
    xy = xy[(rise > 0.3) & (rise < np.abs(emb.stretch_height(xy[:, 0], xy[:, 1])) - 0.2)]
    tree = rng.random(len(xy)) < 0.25
    bushes(wb, xy[~tree, 0], xy[~tree, 1], rng)
    trees(wb, xy[tree, 0], xy[tree, 1], rng, scale=0.7)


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


def _span_sites(wb: WorldBuilder, rng) -> list[tuple[Edge, float, bool]]:
    """Where the sign gantries and overpasses stand, one every 500-1000 m along the median
    (edge, s, whether a gantry: 60 %), chosen before the embankments (a cut under each
    overpass)."""
    sites = []
    for e in [e for e in wb.layout.edges if e.kind == "median"]:
        s = wb.clip_s(e.lane, e.s0, e.s1)
        if s is None:
            continue
        at = float(s[0] + rng.uniform(150, 500))
        while at < s[-1] - 20:
            sites.append((e, at, bool(rng.random() < 0.6)))
            at += float(rng.uniform(500, 1000))
    return sites


def _span(wb: WorldBuilder, e: Edge, at: float, gantry: bool) -> None:
    """A sign gantry (legs beside both carriageways and in the median, a beam with boards over
    the lanes) or an overpass (a deck on abutments and a median pier); legs and abutments
    reach down to the land under them."""
    # median centre to 2 m beyond the rails: half the median, three lanes, the shoulder
    half = e.offset + 2.5 * e.lane.width + 2.5 + 2.0
    (cx, cy), h = wb.edge_points(e, at, 0.0)
    across = float(h) + e.side * np.pi / 2  # from the forward carriageway to the other
    ux, uy = math.cos(across), math.sin(across)
    z = float(wb.ground.height(cx, cy))
    inst = wb.mb.new_instances(1)
    if gantry:
        d = np.array([-half, 0.0, half])
        lx, ly = cx + d * ux, cy + d * uy
        v, t, _ = boxes(lx, ly, wb.ground.footing(lx, ly, 0.35) - 0.2, z + 7.6, 0.5, 0.5, h)
        wb.mb.add(v, t, POLE, inst)
        v, t, _ = boxes(cx, cy, z + 6.8, z + 7.6, 2 * half + 0.5, 0.6, across)
        wb.mb.add(v, t, POLE, inst)
        for side in (-1, 1):
            c = side * half / 2
            v, t, _ = boxes(cx + c * ux, cy + c * uy, z + 5.0, z + 7.4, 0.15, 9.0, h)
            wb.mb.add(v, t, TRAFFIC_SIGN, inst)
    else:  # an overpass: abutments beyond both verges, a median pier, the deck
        for d in (-half - 2.0, half + 2.0):
            ax, ay = cx + d * ux, cy + d * uy
            low = float(wb.ground.height(*rect_points(ax, ay, 14.0, 1.5, float(h))).min())
            v, t, _ = boxes(ax, ay, low - 0.5, z + 6.0, 14.0, 1.5, h)
            wb.mb.add(v, t, BRIDGE, inst)
        v, t, _ = boxes(cx, cy, z - 0.2, z + 5.6, 3.0, 1.2, h)
        wb.mb.add(v, t, BRIDGE, inst)
        v, t, _ = boxes(cx, cy, z + 5.6, z + 6.9, 2 * half + 30.0, 12.0, across)
        wb.mb.add(v, t, BRIDGE, inst)
    wb.occ.mark(cx + np.array([-half, half]) * ux, cy + np.array([-half, half]) * uy)
