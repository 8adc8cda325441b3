"""The objects of the static world, each marked on the occupancy raster as it is placed: boxes
and buildings only where their footprint is free, trees and bushes where their spot is, poles,
street lights, signs, fences, walls and rails along the road edges (cut where they would cross
a road), and trees scattered over free land near the roads.
"""

from __future__ import annotations

import numpy as np

from ..carla_tags import BUILDING, FENCE, GUARD_RAIL, POLE, TRAFFIC_SIGN, VEGETATION, WALL
from .builder import WorldBuilder, rect_points, runs
from .lane_strips import wall_slab
from .lanes import lane_points
from .layout import Edge
from .mesh import blobs, boxes, prisms

# thickness of runs along roads (m): a fence's mesh panels, a wall, a guard rail's W-beam
RUN_THICKNESS = {FENCE: 0.05, WALL: 0.25, GUARD_RAIL: 0.1}


def place_box(
    wb: WorldBuilder, cx, cy, length, width, yaw, z0, z1, label, margin=0.3
) -> int | None:
    """One box object if its footprint is free; returns its instance id."""
    px, py = rect_points(cx, cy, length + 2 * margin, width + 2 * margin, yaw)
    if wb.occ.any(px, py):
        return None
    wb.occ.mark(px, py)
    inst = wb.mb.new_instances(1)
    wb.mb.add_parts((*boxes(cx, cy, z0, z1, length, width, yaw), np.zeros(12, int)), [label], inst)
    return int(inst[0])


def trees(wb: WorldBuilder, x, y, rng, scale=1.0, check=True) -> None:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if check and len(x):
        free = ~wb.occ.taken(x, y)
        x, y = x[free], y[free]
    k = len(x)
    if not k:
        return
    trunk_h = rng.uniform(2.0, 3.5, k) * scale
    crown = rng.uniform(1.8, 3.4, k) * scale
    z = wb.ground.height(x, y)
    inst = wb.mb.new_instances(k)
    v, t, o = prisms(x, y, z - 0.2, z + trunk_h + crown * 0.5, rng.uniform(0.14, 0.25, k), 6)
    wb.mb.add(v, t, VEGETATION, inst[o])
    v, t, o = blobs(x, y, z + trunk_h + crown * 0.7, crown, crown, crown * 0.85, rng)
    wb.mb.add(v, t, VEGETATION, inst[o])
    wb.occ.mark(x, y)


def bushes(wb: WorldBuilder, x, y, rng) -> None:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x):
        free = ~wb.occ.taken(x, y)
        x, y = x[free], y[free]
    k = len(x)
    if not k:
        return
    r = rng.uniform(0.7, 1.6, k)
    z = wb.ground.footing(x, y, 0.7 * r)  # where the crown's underside meets the ground
    inst = wb.mb.new_instances(k)
    v, t, o = blobs(x, y, z + r * 0.5, r, r * rng.uniform(0.8, 1.3, k), r * 0.8, rng, 0.3)
    wb.mb.add(v, t, VEGETATION, inst[o])


def poles(wb: WorldBuilder, x, y, height, label=POLE, radius=0.1) -> np.ndarray:
    x, y = np.asarray(x, float), np.asarray(y, float)
    z = wb.ground.height(x, y)
    inst = wb.mb.new_instances(len(x))
    v, t, o = prisms(x, y, z - 0.1, z + height, radius, 6)
    wb.mb.add(v, t, label, inst[o])
    wb.occ.mark(x, y)
    return inst


def street_lights(wb: WorldBuilder, x, y, heading_to_road, height) -> None:
    """Poles with an arm over the road and a lamp head, all `pole`."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if not len(x):
        return
    inst = poles(wb, x, y, height, radius=0.11)
    z = wb.ground.height(x, y) + height
    arm = 1.6
    ax = x + np.cos(heading_to_road) * arm / 2
    ay = y + np.sin(heading_to_road) * arm / 2
    v, t, o = boxes(ax, ay, z - 0.12, z, arm, 0.1, heading_to_road)
    wb.mb.add(v, t, POLE, inst[o])
    hx = x + np.cos(heading_to_road) * arm
    hy = y + np.sin(heading_to_road) * arm
    v, t, o = boxes(hx, hy, z - 0.3, z - 0.05, 0.7, 0.3, heading_to_road)
    wb.mb.add(v, t, POLE, inst[o])


def signs(wb: WorldBuilder, x, y, facing, rng, height=2.4) -> None:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if not len(x):
        return
    inst = poles(wb, x, y, height, radius=0.05)
    z = wb.ground.height(x, y) + height
    size = rng.uniform(0.6, 0.9, len(x))
    v, t, o = boxes(x, y, z - size * 0.2, z + size * 0.8, 0.06, size, facing)
    wb.mb.add(v, t, TRAFFIC_SIGN, inst[o])


def buildings_along(wb: WorldBuilder, edge: Edge, start_d: float, rng, max_depth=22.0) -> None:
    """A row of buildings facing an edge, `start_d` beyond it."""
    s = edge.s0 + rng.uniform(0, 4)
    while s < edge.s1 - 6:
        width = float(rng.uniform(10, 28))
        s_mid = s + width / 2
        if s_mid > edge.s1 - 3:
            break
        if rng.random() < 0.12:  # an empty lot
            s += width + float(rng.uniform(1, 6))
            continue
        depth = float(rng.uniform(9, max_depth))
        floors = int(rng.choice([1, 2, 2, 3, 3, 4, 5, 6, 8, 10, 14]))
        height = floors * 3.2 + float(rng.uniform(0.3, 1.5))
        (cx, cy), yaw = wb.edge_points(edge, s_mid, start_d + depth / 2)
        width_here = min(width, edge.s1 - s - 1)
        corners = rect_points(cx, cy, width_here, depth, yaw, step=width_here)
        z0 = float(wb.ground.height(*corners).min()) - 0.5
        placed = place_box(
            wb, cx, cy, width_here, depth, float(yaw), z0, z0 + 0.5 + height, BUILDING
        )
        if placed is not None:
            top = float(wb.ground.height(*corners).max())
            _facade(wb, cx, cy, width_here, depth, float(yaw), z0, top, height, placed, rng)
        if placed is not None and rng.random() < 0.3:
            # a rear wing: an L-shaped footprint
            wing_w = width_here * float(rng.uniform(0.3, 0.5))
            wing_d = float(rng.uniform(6, 14))
            sign = rng.choice([-1, 1])
            (wx, wy), _ = wb.edge_points(
                edge,
                s_mid + sign * (width_here - wing_w) / 2,
                start_d + depth + wing_d / 2 - 0.5,
            )
            px, py = rect_points(wx, wy, wing_w, wing_d - 1.0, float(yaw))
            if not wb.occ.any(px, py):
                wb.occ.mark(px, py)
                h2 = max(3.5, height * float(rng.uniform(0.4, 1.0)))
                v, t, _ = boxes(wx, wy, z0, z0 + 0.5 + h2, wing_w, wing_d, float(yaw))
                wb.mb.add(v, t, BUILDING, placed)
        s += width + float(rng.uniform(0.5, 6))


def _facade(
    wb: WorldBuilder, cx, cy, length, width, yaw, z0, ground_top, height, inst, rng
) -> None:
    """Relief that real facades have and scan matching needs: a plinth course and a band
    above the ground floor, each standing a little proud of the walls."""
    plinth = ground_top + float(rng.uniform(0.4, 1.2))
    band = ground_top + float(rng.uniform(3.0, 4.2))
    proud = float(rng.uniform(0.15, 0.35))
    parts = [(z0, plinth)]
    if height > band - ground_top + 1.0:
        parts.append((band, band + float(rng.uniform(0.25, 0.5))))
    for lo, hi in parts:
        v, t, _ = boxes(cx, cy, lo, hi, length + 2 * proud, width + 2 * proud, yaw)
        wb.mb.add(v, t, BUILDING, inst)


def vertical_run(
    wb: WorldBuilder,
    edge: Edge,
    d,
    z0,
    z1,
    label,
    post_every=0.0,
    s0=None,
    s1=None,
    post=(0.1, 0.0),
    off_road=True,
    thickness=None,
):
    """A fence, wall, rail or kerb along an edge, `thickness` (default RUN_THICKNESS[label])
    thick, with posts every `post_every` metres; post = (size, offset outward of the run's
    centre line). With `off_road` the run is cut where it would cross a road (a ramp leaving
    the edge)."""
    s0 = edge.s0 if s0 is None else s0
    s1 = edge.s1 if s1 is None else s1
    s = wb.clip_s(edge.lane, s0, s1)
    if s is None:
        return
    inst = wb.mb.new_instances(1)
    lat = edge.side * (edge.offset + d)
    half = (RUN_THICKNESS[label] if thickness is None else thickness) / 2
    free = np.ones(len(s), dtype=bool)
    if off_road:  # on a road at its centre line and 1 m further out: it crosses one (the
        # raster's cells reach past the edge of the road the run follows)
        free = wb.off_road(lane_points(edge.lane, s, lat)[0])
        free |= wb.off_road(lane_points(edge.lane, s, lat + edge.side * 1.0)[0])
    for a, b in runs(free):
        if b - a >= 2:
            slab = wall_slab(wb.ground, edge.lane, s[a:b], lat, z0, z1, 2 * half)
            wb.mb.add(*slab, label, inst)
    xy, h = lane_points(edge.lane, s[free], lat)
    wb.occ.mark(xy[:, 0], xy[:, 1])
    if post_every > 0:
        size, offset = post
        ps = np.arange(s[0], s[-1], post_every)
        ps = ps[free[np.clip(np.searchsorted(s, ps), 0, len(s) - 1)]]
        (pxy), ph = lane_points(edge.lane, ps, lat + edge.side * offset)
        pz = wb.ground.height(pxy[:, 0], pxy[:, 1])
        v, t, _ = boxes(pxy[:, 0], pxy[:, 1], pz - 0.1, pz + z1 + 0.05, size, size, ph)
        wb.mb.add(v, t, label, inst)


def scatter_trees(wb: WorldBuilder, density_per_ha: float, rng, near: float = 140.0) -> None:
    """Trees scattered over free land near the roads (parks, verges, back yards)."""
    x0, y0, x1, y1 = wb.layout.extent
    area_ha = (x1 - x0) * (y1 - y0) / 1e4
    k = rng.poisson(density_per_ha * area_ha)
    x = rng.uniform(x0 + 3, x1 - 3, k)
    y = rng.uniform(y0 + 3, y1 - 3, k)
    coarse = wb.coarse_roads(8.0)
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~coarse) * 8.0
    i = np.clip(((y - y0) / 8.0).astype(int), 0, dist.shape[0] - 1)
    j = np.clip(((x - x0) / 8.0).astype(int), 0, dist.shape[1] - 1)
    keep = (dist[i, j] < near) & (dist[i, j] > 3)
    taken = np.zeros(k, bool)
    for dx in (-2.0, 0.0, 2.0):
        for dy in (-2.0, 0.0, 2.0):
            taken |= wb.occ.taken(x + dx, y + dy)
    keep &= ~taken
    trees(wb, x[keep], y[keep], rng, scale=float(rng.uniform(0.9, 1.3)))
