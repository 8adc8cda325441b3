"""The road layout every scenario becomes: a highway-env `RoadNetwork` (so highway-env's
vehicles drive on it), the ego's route through it, and the hints the 3D world needs to dress
the roads (which lane edges carry curbs and sidewalks, shoulders or guard rails; where the
intersections are); and what the scenarios share: compass directions, dash patterns, cruise
speeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork

URBAN_DASH = (3.0, 5.0)  # dashed line: 3 m stripe, 5 m gap (urban practice)
HIGHWAY_DASH = (6.0, 12.0)  # 6 m stripe, 12 m gap (motorway practice)

PI2 = math.pi / 2
DIRS = {"E": 0.0, "N": math.pi / 2, "W": math.pi, "S": -math.pi / 2}
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}

# highway-env's scenarios: the ego's cruise speed, the traffic's speeds, the dressing style
ENV_SPEEDS = {
    "merge": (22.0, (18.0, 26.0), "highway"),
    "exit": (22.0, (18.0, 26.0), "highway"),
    "intersection": (10.0, (7.0, 10.0), "open"),
    "roundabout": (12.0, (9.0, 13.0), "open"),
    "racetrack": (10.0, (7.0, 10.0), "open"),
}

EGO_SPEED = {"town": 12.5, "highway": 25.0, **{k: v[0] for k, v in ENV_SPEEDS.items()}}


@dataclass
class Edge:
    """A road boundary along one side of a lane: lateral = side * (offset + d) for d >= 0
    outward from the boundary; the road surface ends at `offset` from the lane centre."""

    lane: AbstractLane
    s0: float
    s1: float
    side: int  # -1 right of the lane direction, +1 left
    offset: float
    kind: str  # "curb" (town sidewalk), "shoulder" (highway verge), "median", "verge"


@dataclass
class Intersection:
    center: np.ndarray  # (2,)
    ext: dict[str, float]  # half-size of the road box towards E, N, W, S
    arms: frozenset[str]
    hw: dict[str, float]  # road half-width (lanes and parking) towards each direction
    lanes_hw: dict[str, float]  # half-width of the driving lanes towards each direction
    corner_radius: float
    lights: bool


@dataclass
class RoadLayout:
    scenario: str
    style: str  # town | highway | open
    seed: int
    network: RoadNetwork
    route: list[LaneIndex]
    start_s: float  # the ego's start on route[0]
    ego_speed: float
    traffic_speed: tuple[float, float]
    traffic_count: int  # vehicles kept around the ego
    extent: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the world
    dash: tuple[float, float]
    edges: list[Edge] = field(default_factory=list)
    strips: list[tuple[AbstractLane, float, float, float, float]] = field(default_factory=list)
    intersections: list[Intersection] = field(default_factory=list)
    no_markings: set[LaneIndex] = field(default_factory=set)
    sidewalk_width: float = 0.0
    median_wall: bool = False

    def lanes(self) -> list[tuple[LaneIndex, AbstractLane]]:
        return [
            ((a, b, i), lane)
            for a, tos in self.network.graph.items()
            for b, lanes in tos.items()
            for i, lane in enumerate(lanes)
        ]
