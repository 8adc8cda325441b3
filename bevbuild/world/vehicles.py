"""Vehicles within what a car can do: highway-env `IDMVehicle`s that slow for curves and
turns (a target speed capped so that each curve is reached at min(sqrt(a_lat · radius),
yaw_rate · radius), a_lat = 3 m/s² and yaw_rate = 0.5 rad/s, braking at 2 m/s²) and steer at
a yaw rate of at most min(0.7 rad/s, 4 m/s² / speed); they look up their lane among the
current lane's neighbours and successors only, and their neighbours within 120 m (highway-env
searches every lane and every vehicle of the road at each step, which dominates a large
town).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from .bodies import VEHICLE_SIZE

LATERAL_ACCEL = 3.0  # m/s², the speed planned for curves: sqrt(a R) ...
YAW_RATE = 0.5  # rad/s, ... and at most YAW_RATE R
MAX_LATERAL_ACCEL = 4.0  # m/s², what steering may ever ask (lane changes, corrections)
MAX_YAW_RATE = 0.7  # rad/s (40°/s), likewise
BRAKING = 2.0  # m/s², before curves


class Car(IDMVehicle):
    """An IDM vehicle with a fast lane lookup, curve speeds, and random turns when it has no
    route of its own."""

    # highway-env's IDM/MOBIL defaults, pinned: its environments overwrite IDMVehicle's class
    # attributes (intersection-v0 does), which would change our traffic from run to run
    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    DISTANCE_WANTED = 5.0 + IDMVehicle.LENGTH
    TIME_WANTED = 1.5
    DELTA = 4.0
    POLITENESS = 0.0
    LANE_CHANGE_MIN_ACC_GAIN = 0.2
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
    LANE_CHANGE_DELAY = 1.0

    def __init__(self, road, position, heading, speed, lane_index, cruise, route, label, traffic):
        self.traffic = traffic
        self.label = label
        self.cruise = cruise
        self.LENGTH, self.WIDTH = VEHICLE_SIZE[label][:2]
        # created off the road, then put on its lane: highway-env would search every lane
        super().__init__(
            None, position, heading, speed, target_lane_index=lane_index, target_speed=cruise,
            route=route, enable_lane_change=traffic.lane_changes,
        )  # fmt: skip
        self.road = road
        self.lane_index = lane_index
        self.lane = road.network.get_lane(lane_index)

    def on_state_update(self) -> None:
        net = self.road.network
        a, b, i = self.target_lane_index
        cands = {self.lane_index, self.target_lane_index, *net.side_lanes(self.target_lane_index)}
        for c, lanes in net.graph.get(b, {}).items():
            cands.add((b, c, min(i, len(lanes) - 1)))
        best = min(
            sorted(cands, key=str),
            key=lambda li: net.get_lane(li).distance_with_heading(self.position, self.heading),
        )
        self.lane_index = best
        self.lane = net.get_lane(best)

    def act(self, action=None) -> None:
        if self is self.traffic.ego:
            self._route_lane()
        elif len(self.route) < 3:
            self.traffic.extend_route(self)
        self.target_speed = min(self.cruise, self._curve_speed())
        super().act(action)
        if "steering" in self.action:
            self.action["steering"] = self._limit_steering(self.action["steering"])

    def _limit_steering(self, steering: float) -> float:
        """The steering angle clipped so that the yaw rate of highway-env's bicycle model,
        speed sin(beta) / (length / 2) with tan(beta) = tan(steering) / 2, stays within
        min(MAX_YAW_RATE, MAX_LATERAL_ACCEL / speed)."""
        speed = max(float(self.speed), 1.0)
        rate = min(MAX_YAW_RATE, MAX_LATERAL_ACCEL / speed)
        sin_beta = min(1.0, rate * self.LENGTH / 2 / speed)
        limit = math.atan(2 * math.tan(math.asin(sin_beta)))
        return float(np.clip(steering, -limit, limit))

    def _route_lane(self) -> None:
        """On a road of several lanes, aim for the lane whose end meets the next road of the
        route (a left turn leaves from the inner lane): a lane change well before the turn."""
        a, b, i = self.target_lane_index
        route = self.route or []
        if self.lane_index[:2] != (a, b) or len(route) < 2 or route[0][:2] != (a, b):
            return
        lane = self.traffic.route_lane(a, b, route[1][1])
        if lane is not None and lane != i:
            self.target_lane_index = (a, b, lane)

    def lane_distance_to(self, other, lane=None) -> float:
        # Past the switch to the next road, measure gaps along it: projected on the lane being
        # left, a vehicle just ahead on a curve the other way can seem right on top of us.
        if lane is None and self.target_lane_index[:2] != self.lane_index[:2]:
            lane = self.road.network.get_lane(self.target_lane_index)
        return super().lane_distance_to(other, lane)

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(
            self.speed, 0.0
        )  # IDM brakes hard behind a close vehicle: stop, never reverse

    def _curve_speed(self) -> float:
        """The highest speed from which every curve ahead is reached at its own speed limit,
        sqrt(a_lat R), braking at BRAKING: min over curves of sqrt(a_lat R + 2 b d)."""
        net = self.road.network
        lane = net.get_lane(self.target_lane_index)
        limit = _curve_limit(self.traffic.radius(self.target_lane_index[:2]), 0.0)
        ahead = lane.length - lane.local_coordinates(self.position)[0]
        look = 10.0 + self.speed**2 / (2 * BRAKING)
        for a, b, _ in self.route or []:
            if ahead > look:
                break
            if (a, b) == self.target_lane_index[:2] or b not in net.graph.get(a, {}):
                continue
            limit = min(limit, _curve_limit(self.traffic.radius((a, b)), max(ahead, 0.0)))
            ahead += net.graph[a][b][0].length
        return limit


def _curve_limit(radius: float, distance: float) -> float:
    """The speed from which a curve of `radius` this far ahead is reached at its own limit."""
    if not math.isfinite(radius):
        return math.inf
    at_curve = min(LATERAL_ACCEL * radius, (YAW_RATE * radius) ** 2)
    return math.sqrt(at_curve + 2 * BRAKING * distance)


class NearRoad(Road):
    """A highway-env Road whose vehicles only look for neighbours within PERCEPTION metres
    (highway-env projects every vehicle of the road onto the lane, for every vehicle), and
    only at those inside the lane's box (`lane_box`). Vehicles do not move between `refresh`
    and their steps: a vehicle's coordinates on a lane are computed once in between."""

    PERCEPTION = 120.0

    def refresh(self) -> None:
        self._xy = np.array([v.position for v in self.vehicles]).reshape(-1, 2)
        self._local: dict = {}  # (lane, vehicle) -> lane.local_coordinates(vehicle.position)

    def _local_coordinates(self, lane, vehicle) -> tuple[float, float]:
        key = (id(lane), id(vehicle))
        if key not in self._local:
            self._local[key] = lane.local_coordinates(vehicle.position)
        return self._local[key]

    def lane_box(self, lane) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) corners of a box holding every position `lane.on_lane(..., margin=1)`
        accepts: its centre line sampled every 0.5 m from VEHICLE_LENGTH before its start to
        VEHICLE_LENGTH past its end, grown by half its width, the margin and 1 m of slack (the
        lanes whose local coordinates invert `position` exactly; any other lane: no box)."""
        boxes = self.__dict__.setdefault("_boxes", {})
        box = boxes.get(id(lane))
        if box is None:
            box = (np.full(2, -np.inf), np.full(2, np.inf))
            if type(lane) in (StraightLane, SineLane, CircularLane):
                ends = lane.VEHICLE_LENGTH
                s = np.linspace(-ends, lane.length + ends, int((lane.length + 2 * ends) / 0.5) + 2)
                centre = np.array([lane.position(float(v), 0.0) for v in s])
                grow = lane.width / 2 + 1.0 + 1.0
                box = (centre.min(0) - grow, centre.max(0) + grow)
            boxes[id(lane)] = box
        return box

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = self._local_coordinates(lane, vehicle)[0]
        s_front = s_rear = v_front = v_rear = None
        low, high = self.lane_box(lane)
        near = np.flatnonzero(
            (np.abs(self._xy - vehicle.position).max(1) < self.PERCEPTION)
            & (self._xy >= low).all(1)
            & (self._xy <= high).all(1)
        )
        for i in near:
            v = self.vehicles[i]
            if v is vehicle:
                continue
            s_v, lat_v = self._local_coordinates(lane, v)
            if not lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear
