"""Routes through a road network: which roads continue a road, and the ego's random drive
(never reversing; a dead end gets a straight extension lane).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from .lanes import heading_vector, lane_points, wrap_angle
from .layout import RoadLayout


def successors(net: RoadNetwork, index: tuple[str, str]) -> list[str]:
    """Roads that continue road `index` without reversing (no U-turns at dead ends)."""
    a, b = index
    lane = net.graph[a][b][0]
    end, heading = lane_points(lane, lane.length)
    out = []
    for c, lanes in net.graph.get(b, {}).items():
        start, h2 = lane_points(lanes[0], 0.0)
        gap = min(
            float(
                np.linalg.norm(lane_points(lane, lane.length, 0.0)[0] - lane_points(other, 0.0)[0])
            )
            for other in lanes
        )
        if abs(float(wrap_angle(h2 - heading))) < math.radians(100) and gap < 6.0:
            out.append(c)
    return out


def _turn(net: RoadNetwork, a: str, b: str, c: str) -> float:
    """Heading change from road (a, b) into road (b, c), following one-way chains."""
    h0 = lane_points(net.graph[a][b][0], net.graph[a][b][0].length)[1]
    prev, cur = b, c
    for _ in range(4):
        lane = net.graph[prev][cur][0]
        h1 = lane_points(lane, lane.length)[1]
        nxt = net.graph.get(cur, {})
        if len(nxt) != 1:
            break
        prev, cur = cur, next(iter(nxt))
    return float(wrap_angle(h1 - h0))


def plan_route(
    layout: RoadLayout, distance_m: float, rng: np.random.Generator, straight_weight: float = 1.0
) -> None:
    """Extend layout.route (or start one) with a random drive of at least `distance_m` beyond
    the start, never reversing; a dead end gets a straight extension lane."""
    net = layout.network
    route = list(layout.route)
    if not route:
        roads = sorted((a, b) for a, tos in net.graph.items() for b in tos if "~" not in b)
        long = [r for r in roads if net.graph[r[0]][r[1]][0].length > 40] or roads
        pool = [r for r in long if len(successors(net, r)) > 1] or long
        a, b = pool[int(rng.integers(len(pool)))]
        route = [(a, b, None)]
    length = -layout.start_s + sum(net.graph[a][b][0].length for a, b, _ in route)
    while length < distance_m:
        a, b, _ = route[-1]
        nxt = successors(net, (a, b))
        if not nxt:
            ext = f"{b}~ext"
            extra = distance_m - length + 150.0
            for lane in net.graph[a][b]:
                end, h = lane_points(lane, lane.length)
                net.add_lane(
                    b,
                    ext,
                    StraightLane(
                        end,
                        end + heading_vector(float(h)) * extra,
                        lane.width,
                        lane.line_types,
                        speed_limit=lane.speed_limit,
                    ),
                )
            route.append((b, ext, None))
            length += extra
            break
        weights = np.array(
            [1.0 if abs(_turn(net, a, b, c)) > math.radians(30) else straight_weight for c in nxt]
        )
        c = nxt[int(rng.choice(len(nxt), p=weights / weights.sum()))]
        route.append((b, c, None))
        length += net.graph[b][c][0].length
    layout.route = route


def route_points(layout: RoadLayout, step: float = 5.0) -> np.ndarray:
    """(M, 2) points along the ego route's first lanes, from the start."""
    pts = []
    for a, b, _ in layout.route:
        lane = layout.network.graph[a][b][0]
        s = np.arange(0, lane.length, step)
        pts.append(lane_points(lane, s)[0])
    return np.concatenate(pts) if pts else np.zeros((0, 2))
