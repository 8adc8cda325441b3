"""A town's dressing: sidewalks on curbs, junction corners, crossings, stop lines and traffic
lights, street furniture, parked vehicles, buildings, hedges, walls and fences.
"""

from __future__ import annotations

import math

import numpy as np

from ..carla_tags import (
    CAR,
    FENCE,
    POLE,
    ROAD_MARKING,
    SIDEWALK,
    STATIC,
    TRAFFIC_LIGHT,
    TRUCK,
    VEGETATION,
    WALL,
)
from .bodies import VEHICLE_SIZE, vehicle_template
from .builder import WorldBuilder, rect_points
from .furniture import (
    buildings_along,
    place_box,
    poles,
    scatter_trees,
    signs,
    street_lights,
    trees,
    vertical_run,
)
from .lane_strips import surface_strip, wall_strip
from .lanes import lane_points
from .layout import DIRS, OPPOSITE, Edge
from .mesh import boxes, strip_triangles
from .surfaces import CURB_HEIGHT, MARKING_LIFT, TERRAIN_DROP, patch

# street furniture: (label, length, width, height, distance from the curb or None for
# the back of the sidewalk)
FURNITURE = (
    (STATIC, 1.8, 0.6, 0.9, None),  # bench
    (STATIC, 0.6, 0.6, 1.1, 0.5),  # litter bin
    (STATIC, 1.2, 1.2, 0.7, None),  # planter
    (POLE, 0.2, 0.2, 0.9, 0.35),  # bollard
    (STATIC, 0.5, 0.4, 1.3, None),  # utility box
    (STATIC, 3.5, 1.6, 2.6, None),  # bus shelter
)


def dress_town(wb: WorldBuilder) -> None:
    lay, g, mb = wb.layout, wb.ground, wb.mb
    sw = lay.sidewalk_width
    rng = wb.rng(1)
    curbs = [e for e in lay.edges if e.kind == "curb"]
    # sidewalks: a slab on a 15 cm curb beyond every street edge
    for e in curbs:
        s = wb.clip_s(e.lane, e.s0, e.s1)
        if s is None:
            continue
        a, b = e.side * e.offset, e.side * (e.offset + sw)
        mb.add(*surface_strip(g, e.lane, s, a, b, CURB_HEIGHT), SIDEWALK)
        mb.add(*wall_strip(g, e.lane, s, a, -0.02, CURB_HEIGHT), SIDEWALK)
        mb.add(*wall_strip(g, e.lane, s, b, -TERRAIN_DROP - 0.02, CURB_HEIGHT), SIDEWALK)
        wb.mark_lane(e.lane, s, min(a, b), max(a, b))
    for it in lay.intersections:
        _intersection(wb, it)
    # street furniture along the sidewalks
    for e in curbs:
        if e.s1 - e.s0 < 8:
            continue
        if e.s1 - e.s0 > 25:
            s = np.arange(e.s0 + rng.uniform(4, 16), e.s1 - 4, rng.uniform(26, 36))
            xy, h = wb.edge_points(e, s, 0.45)
            toward_road = h - e.side * np.pi / 2
            street_lights(wb, xy[:, 0], xy[:, 1], toward_road, rng.uniform(7.0, 8.5))
        if rng.random() < 0.75:
            s = np.arange(e.s0 + rng.uniform(3, 8), e.s1 - 3, rng.uniform(8, 14))
            xy, _ = wb.edge_points(e, s, sw - 0.8)
            trees(wb, xy[:, 0], xy[:, 1], rng, check=False)  # tree pits in the sidewalk
        if rng.random() < 0.35:
            s = e.s0 + rng.uniform(5, max(6, e.s1 - e.s0 - 5))
            xy, h = wb.edge_points(e, [s], 0.5)
            signs(wb, xy[:, 0], xy[:, 1], h, rng)
        _furniture(wb, e, rng)
    # parked cars on the parking strips
    for lane, s0, s1, lat0, lat1 in lay.strips:
        s = s0 + 6 + np.cumsum(rng.uniform(5.6, 7.5, int((s1 - s0) / 5.6) + 1))
        s = s[(s < s1 - 6) & (rng.random(len(s)) < 0.6)]
        if not len(s):
            continue
        xy, h = lane_points(lane, s, (lat0 + lat1) / 2)
        truck = rng.random(len(s)) < 0.08
        for k in range(len(s)):
            label = TRUCK if truck[k] else CAR
            _vehicle(wb, xy[k, 0], xy[k, 1], float(h[k]), label)
    # buildings, hedges, walls beyond the sidewalks
    for e in curbs:
        if e.s1 - e.s0 < 12:
            continue
        setback = float(rng.uniform(0.5, 6.0))
        buildings_along(wb, e, sw + setback, rng)
        if setback > 2.0 and rng.random() < 0.7:
            d = sw + setback / 2
            kind = rng.random()
            if kind < 0.5:
                s = wb.clip_s(e.lane, e.s0 + 2, e.s1 - 2)
                if s is not None:
                    _hedge(wb, e, s, d)
            elif kind < 0.75:
                h = float(rng.uniform(0.7, 1.8))
                vertical_run(wb, e, d, 0.0, h, WALL, 0.0, e.s0 + 3, e.s1 - 3)
            else:
                h = float(rng.uniform(1.0, 1.8))
                vertical_run(wb, e, d, 0.0, h, FENCE, 2.5, e.s0 + 3, e.s1 - 3)
    scatter_trees(wb, 2.5, rng, near=120.0)


def _furniture(wb: WorldBuilder, e: Edge, rng) -> None:
    """Benches, bins, planters, bollards and shelters along a sidewalk."""
    sw = wb.layout.sidewalk_width
    s = e.s0 + 2 + np.cumsum(rng.uniform(6, 22, int((e.s1 - e.s0) / 6) + 1))
    for sk in s[s < e.s1 - 2]:
        kind = int(rng.choice(len(FURNITURE), p=[0.22, 0.25, 0.15, 0.25, 0.1, 0.03]))
        label, length, width, height, d = FURNITURE[kind]
        d = sw - width / 2 - 0.2 if d is None else d
        (xy), h = wb.edge_points(e, np.array([sk]), d)
        z = float(wb.ground.height(xy[0, 0], xy[0, 1])) + CURB_HEIGHT
        place_box(
            wb, xy[0, 0], xy[0, 1], length, width, float(h[0]), z - 0.1, z + height, label, 0.1
        )


def _hedge(wb: WorldBuilder, e: Edge, s, d) -> None:
    lat = e.side * (e.offset + d)
    inst = wb.mb.new_instances(1)
    for lat_o in (lat - 0.4, lat + 0.4):
        wb.mb.add(*wall_strip(wb.ground, e.lane, s, lat_o, -0.05, 1.2), VEGETATION, inst)
    wb.mb.add(*surface_strip(wb.ground, e.lane, s, lat - 0.4, lat + 0.4, 1.2), VEGETATION, inst)
    xy, _ = lane_points(e.lane, s, lat)
    wb.occ.mark(xy[:, 0], xy[:, 1])


def _vehicle(wb: WorldBuilder, x, y, yaw, label) -> None:
    v, t = vehicle_template(label)
    c, s = math.cos(yaw), math.sin(yaw)
    z = float(wb.ground.height(x, y))
    world = np.stack([x + c * v[:, 0] - s * v[:, 1], y + s * v[:, 0] + c * v[:, 1], z + v[:, 2]], 1)
    inst = wb.mb.new_instances(1)
    wb.mb.add(world, t, label, inst)
    length, width, _ = VEHICLE_SIZE[label]
    px, py = rect_points(x, y, length, width, yaw)
    wb.occ.mark(px, py)


def _intersection(wb: WorldBuilder, it) -> None:
    """Corner sidewalks, sidewalks across missing arms, crossings, stop lines, lights."""
    g, mb, sw = wb.ground, wb.mb, wb.layout.sidewalk_width
    cx, cy = it.center
    e = it.ext
    rho = it.corner_radius
    quads = {("E", "N"): (1, 1), ("N", "W"): (-1, 1), ("W", "S"): (-1, -1), ("S", "E"): (1, -1)}
    for (a, b), (sx, sy) in quads.items():
        if a in it.arms and b in it.arms:
            # quarter disk of the curb radius, centred on the box corner
            ox = cx + sx * e["E" if sx > 0 else "W"]
            oy = cy + sy * e["N" if sy > 0 else "S"]
            ang0 = math.atan2(-sy, -sx)
            phi = ang0 + np.linspace(-np.pi / 4, np.pi / 4, 9)
            ax, ay = ox + rho * np.cos(phi), oy + rho * np.sin(phi)
            fan_x = np.concatenate([[ox], ax])
            fan_y = np.concatenate([[oy], ay])
            fz = g.height(fan_x, fan_y) + CURB_HEIGHT
            tri = np.stack([np.zeros(8, int), np.arange(1, 9), np.arange(2, 10)], 1)
            mb.add(np.stack([fan_x, fan_y, fz], 1), tri, SIDEWALK)
            gz = g.height(ax, ay)
            wall = np.stack(
                [np.stack([ax, ay, gz - 0.02], 1), np.stack([ax, ay, gz + CURB_HEIGHT], 1)], 1
            )
            mb.add(wall.reshape(-1, 3), strip_triangles(1, 9), SIDEWALK)
            px, py = np.meshgrid(np.linspace(0, 1, 8), np.linspace(0, 1, 8))
            wb.occ.mark(ox - sx * rho * px, oy - sy * rho * py)
    for d in "ENWS":
        if d in it.arms:
            continue
        # a straight sidewalk across the side with no arm
        if d in "NS":
            sy = 1 if d == "N" else -1
            y0 = cy + sy * e[d]
            x0 = cx - e["W"] - (sw if "W" not in it.arms else 0)
            x1 = cx + e["E"] + (sw if "E" not in it.arms else 0)
            rect = (x0, min(y0, y0 + sy * sw), x1, max(y0, y0 + sy * sw))
            curb = ((x0, y0), (x1, y0))
        else:
            sx = 1 if d == "E" else -1
            x0 = cx + sx * e[d]
            y0 = cy - e["S"] - (sw if "S" not in it.arms else 0)
            y1 = cy + e["N"] + (sw if "N" not in it.arms else 0)
            rect = (min(x0, x0 + sx * sw), y0, max(x0, x0 + sx * sw), y1)
            curb = ((x0, y0), (x0, y1))
        patch(wb, *rect, CURB_HEIGHT, SIDEWALK, step=3.0)
        (ax, ay), (bx, by) = curb
        t = np.linspace(0, 1, 12)
        xs, ys = ax + (bx - ax) * t, ay + (by - ay) * t
        gz = g.height(xs, ys)
        wall = np.stack(
            [np.stack([xs, ys, gz - 0.02], 1), np.stack([xs, ys, gz + CURB_HEIGHT], 1)], 1
        )
        mb.add(wall.reshape(-1, 3), strip_triangles(1, 12), SIDEWALK)
        xx, yy = np.meshgrid(np.linspace(rect[0], rect[2], 40), np.linspace(rect[1], rect[3], 12))
        wb.occ.mark(xx, yy)
    # zebra crossings and stop lines on every arm, traffic lights at junctions
    for d in sorted(it.arms):
        u = np.array([math.cos(DIRS[d]), math.sin(DIRS[d])])
        n = np.array([-u[1], u[0]])
        hw_lanes = it.lanes_hw[d]
        base = it.center + u * (e[d] + 0.8)
        offs = np.arange(-hw_lanes + 0.5, hw_lanes - 0.4, 1.0)
        for o in offs:
            _quad(wb, base + n * o, u, n, 3.0, 0.5)
        # arriving traffic (heading -u) keeps right, on the +n half of the arm
        stop_c = it.center + u * (e[d] + 4.4) + n * (hw_lanes / 2)
        _quad(wb, stop_c, u, n, 0.3, hw_lanes - 0.3)
        if it.lights:
            # arriving traffic keeps right: its light stands on the right-hand corner
            h_in = DIRS[OPPOSITE[d]]
            right = np.array([math.cos(h_in - np.pi / 2), math.sin(h_in - np.pi / 2)])
            p = it.center + u * (e[d] + 1.5) + right * (it.hw[d] + 0.7)
            inst = poles(wb, [p[0]], [p[1]], 5.2, radius=0.12)
            z = float(g.height(p[0], p[1]))
            arm_len = max(2.0, hw_lanes * 0.8)
            arm_c = p - right * arm_len / 2
            yaw = math.atan2(-right[1], -right[0])
            v, t, _ = boxes(arm_c[0], arm_c[1], z + 5.0, z + 5.2, arm_len, 0.15, yaw)
            mb.add(v, t, POLE, inst)
            for q, z_lo in ((p - right * arm_len, z + 4.0), (p, z + 2.6)):
                v, t, _ = boxes(q[0], q[1], z_lo, z_lo + 1.0, 0.35, 0.35, DIRS[d])
                mb.add(v, t, TRAFFIC_LIGHT, inst)


def _quad(wb: WorldBuilder, center, u, n, length, width) -> None:
    c = np.asarray(center)
    pts = np.array([c + u * a * length / 2 + n * b * width / 2 for a in (-1, 1) for b in (-1, 1)])
    z = wb.ground.height(pts[:, 0], pts[:, 1]) + MARKING_LIFT
    wb.mb.add(np.column_stack([pts, z]), [[0, 1, 3], [0, 3, 2]], ROAD_MARKING)
