"""highway-env's own scenarios (`merge`, `intersection`, `roundabout`, `racetrack`, `exit`):
their road networks, unchanged, with balloon loops closing the dead ends that have a lane back
beside them.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from highway_env.road.lane import CircularLane
from highway_env.road.road import RoadNetwork

from .lanes import N, arc_lane, heading_vector, lane_points, wrap_angle
from .layout import ENV_SPEEDS, HIGHWAY_DASH, URBAN_DASH, RoadLayout
from .routes import successors


def env_network(scenario: str) -> RoadNetwork:
    """The road network of a highway-env environment (`merge`, `intersection`, …)."""
    from highway_env.envs.exit_env import ExitEnv
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.racetrack_env import RacetrackEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    cls = {
        "merge": MergeEnv,
        "intersection": IntersectionEnv,
        "roundabout": RoundaboutEnv,
        "racetrack": RacetrackEnv,
        "exit": ExitEnv,
    }[scenario]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = cls.__new__(cls)
        env.config = env.default_config()
        env.np_random = np.random.default_rng(0)
        env.road = None
        make = getattr(env, "_make_road", None) or env._create_road
        make()
    return env.road.network


def _sweep(ph0: float, ph1: float, ccw: bool) -> float:
    """The end phase reached from ph0 turning towards ph1 the given way round."""
    return ph0 + (ph1 - ph0) % (2 * np.pi) if ccw else ph0 - (ph0 - ph1) % (2 * np.pi)


def balloon_loop(a_end, heading, b_start, width, speed, r1=10.0, r2=15.0) -> list[CircularLane]:
    """A turn-around from a lane ending at a_end (heading `heading`) into a lane that starts
    at b_start beside it the opposite way: an arc away from b, a wide arc the other way round
    past the far side, and an arc back into b (a balloon loop)."""
    d = heading_vector(heading)
    left = np.array([-d[1], d[0]])
    offset = float(np.dot(b_start - a_end, left))
    n = left * (1.0 if offset > 0 else -1.0)  # towards b
    ccw_b = offset < 0  # the first and last arcs turn away from b
    delta = abs(offset)
    c = math.sqrt(max((r1 + r2) ** 2 - (delta / 2 + r1) ** 2, 1.0))
    c1, c3 = a_end - n * r1, b_start + n * r1
    c2 = (a_end + b_start) / 2 + d * c

    def phase(p, centre) -> float:
        return math.atan2(p[1] - centre[1], p[0] - centre[0])

    ph_a = phase(a_end, c1)
    ph_t1 = _sweep(ph_a, phase(c2, c1), ccw_b)
    ph2_0 = phase(c1, c2)
    ph2_1 = _sweep(ph2_0, phase(c3, c2), not ccw_b)
    ph3_0 = phase(c2, c3)
    ph_b = _sweep(ph3_0, phase(b_start, c3), ccw_b)
    lines = [N, N]
    return [
        arc_lane(c1, r1, ph_a, ph_t1, width, lines, speed),
        arc_lane(c2, r2, ph2_0, ph2_1, width, lines, speed),
        arc_lane(c3, r1, ph3_0, ph_b, width, lines, speed),
    ]


def add_turnarounds(net: RoadNetwork) -> None:
    """Close dead ends that have a lane back into the network beside them with a balloon loop,
    so a drive through highway-env's compact scenarios can go on for ever."""
    starts = []
    for c, tos in net.graph.items():
        for lanes in tos.values():
            p, h = lane_points(lanes[0], 0.0)
            starts.append((c, p, float(h)))
    for a, b in sorted((a, b) for a, tos in net.graph.items() for b in tos):
        if successors(net, (a, b)):
            continue
        lane = net.graph[a][b][-1]
        end, h = lane_points(lane, lane.length)
        for c, p, hc in starts:
            left = np.array([-math.sin(h), math.cos(h)])
            off = float(np.dot(p - end, left))
            along = float(np.dot(p - end, heading_vector(float(h))))
            if 2.0 < abs(off) < 12.0 and abs(along) < 3.0 and abs(wrap_angle(hc - h - np.pi)) < 0.3:
                loop = balloon_loop(end, float(h), p, lane.width, lane.speed_limit or 10.0)
                nodes = [b, f"{b}~loop1", f"{b}~loop2", c]
                for i, piece in enumerate(loop):
                    net.add_lane(nodes[i], nodes[i + 1], piece)
                break


def build_env_scenario(scenario: str, seed: int) -> RoadLayout:
    net = env_network(scenario)
    add_turnarounds(net)
    ego_speed, traffic_speed, style = ENV_SPEEDS[scenario]
    return RoadLayout(
        scenario=scenario,
        style=style,
        seed=seed,
        network=net,
        route=[],
        start_s=5.0,
        ego_speed=ego_speed,
        traffic_speed=traffic_speed,
        traffic_count=10,
        extent=(0, 0, 0, 0),
        dash=HIGHWAY_DASH if style == "highway" else URBAN_DASH,
    )
