"""The procedural highway: two carriageways of three lanes built from highway-env
`StraightLane`s and `CircularLane`s, with gentle curves, a paved median and hard shoulders.
Traffic keeps right.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from .lanes import CL, N, S, arc_lane, heading_vector, lane_points
from .layout import EGO_SPEED, HIGHWAY_DASH, Edge, RoadLayout

HIGHWAY_LANE_WIDTH = 3.75


def build_highway(seed: int, length_m: float) -> RoadLayout:
    rng = np.random.default_rng([seed, 0x68])
    w = HIGHWAY_LANE_WIDTH
    k_lanes = 3
    median = 3.0  # paved, between the inner edge lines
    shoulder = 2.5
    speed = 30.0
    # centre line: straight lead-in, then alternating arcs and straights
    segments: list[tuple] = [("straight", 250.0)]
    total = 250.0
    while total < length_m + 250:
        radius = float(rng.uniform(450, 1000))
        angle = float(rng.uniform(12, 35)) * float(rng.choice([-1, 1]))
        segments.append(("arc", radius, math.radians(angle)))
        total += radius * math.radians(abs(angle))
        straight = float(rng.uniform(120, 380))
        segments.append(("straight", straight))
        total += straight
    net = RoadNetwork()
    edges: list[Edge] = []
    strips = []
    pos, heading = np.zeros(2), 0.0
    offsets = [median / 2 + (k + 0.5) * w for k in range(k_lanes)]  # right of travel
    forward_nodes = [f"f{i}" for i in range(len(segments) + 1)]
    reverse_nodes = [f"r{i}" for i in range(len(segments) + 1)]
    for i, seg in enumerate(segments):
        d = heading_vector(heading)
        left = np.array([-d[1], d[0]])
        fwd, rev = [], []
        if seg[0] == "straight":
            end = pos + d * seg[1]
            new_heading = heading
            for o in offsets:
                fwd.append(StraightLane(pos - left * o, end - left * o, w, speed_limit=speed))
                rev.append(StraightLane(end + left * o, pos + left * o, w, speed_limit=speed))
        else:
            radius, angle = seg[1], seg[2]
            sign = 1 if angle > 0 else -1
            center = pos + left * radius * sign
            ph0 = math.atan2(*(pos - center)[::-1])
            ph1 = ph0 + angle
            for o in offsets:
                r_f = radius + o * sign  # the forward lanes lie right of the centre line
                r_r = radius - o * sign
                fwd.append(arc_lane(center, r_f, ph0, ph1, w, None, speed))
                rev.append(arc_lane(center, r_r, ph1, ph0, w, None, speed))
            end = center + radius * heading_vector(ph1)
            new_heading = heading + angle
        for lanes in (fwd, rev):
            for k, lane in enumerate(lanes):
                inner, outer = k == 0, k == k_lanes - 1
                lane.line_types = [CL if outer else S, CL if inner else N]
        for lane in fwd:
            net.add_lane(forward_nodes[i], forward_nodes[i + 1], lane)
        for lane in rev:
            net.add_lane(reverse_nodes[i + 1], reverse_nodes[i], lane)
        for lanes in (fwd, rev):
            outer_lane, inner_lane = lanes[-1], lanes[0]
            strips.append((outer_lane, 0.0, outer_lane.length, -w / 2 - shoulder, -w / 2))
            strips.append((inner_lane, 0.0, inner_lane.length, w / 2, w / 2 + median / 2 + 0.05))
            edges.append(Edge(outer_lane, 0.0, outer_lane.length, -1, w / 2 + shoulder, "shoulder"))
        edges.append(Edge(fwd[0], 0.0, fwd[0].length, 1, w / 2 + median / 2, "median"))
        pos, heading = end, new_heading
    pts = np.concatenate(
        [lane_points(lane, np.linspace(0, lane.length, 20))[0] for _, lane in _lanes(net)]
    )
    margin = 130.0
    extent = (*(pts.min(0) - margin), *(pts.max(0) + margin))
    route = [(forward_nodes[i], forward_nodes[i + 1], None) for i in range(len(segments))]
    return RoadLayout(
        scenario="highway",
        style="highway",
        seed=seed,
        network=net,
        route=route,
        start_s=140.0,
        ego_speed=EGO_SPEED["highway"],
        traffic_speed=(21.0, 29.0),
        traffic_count=22,
        extent=extent,
        dash=HIGHWAY_DASH,
        edges=edges,
        strips=strips,
        median_wall=bool(rng.random() < 0.35),
    )


def _lanes(net: RoadNetwork):
    for a, tos in net.graph.items():
        for b, lanes in tos.items():
            for i, lane in enumerate(lanes):
                yield (a, b, i), lane
