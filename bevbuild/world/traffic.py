"""The ego and the traffic: highway-env vehicles stepped at the LiDAR rate, and pedestrians.

The ego is a highway-env `IDMVehicle` following the layout's route (it keeps its distance to
the vehicle ahead, and slows for curves and turns: its target speed is capped so that it
reaches each curve at min(sqrt(a_lat · radius), yaw_rate · radius), a_lat = 3 m/s² and
yaw_rate = 0.5 rad/s, braking at 2 m/s²; on a road of several lanes it moves to the lane that
leads into its next road). Every vehicle steers within what a car can do: its yaw rate is at
most min(0.7 rad/s, 4 m/s² / speed) (highway-env's controller alone asks for turns and lane
changes no car makes, which odometry does not follow). Traffic is
IDM/MOBIL vehicles (cars, trucks, buses) that pick a random road at every junction; a fixed
number of them is kept around the ego: vehicles far behind are removed and new ones appear
beyond the sensor range.
Pedestrians walk back and forth along the sidewalks. Everything is deterministic for a seed.

The vehicles and their limits: vehicles.py; the pedestrians: `Pedestrians`, below.
"""

from __future__ import annotations

import math

import numpy as np

from ..carla_tags import BUS, CAR, PEDESTRIAN, TRUCK
from .ground import Ground
from .lanes import lane_points, lane_radius
from .layout import RoadLayout
from .lidar import DynamicObjects
from .routes import successors
from .surfaces import CURB_HEIGHT
from .vehicles import Car, NearRoad

SIDEWALK_LIFT = CURB_HEIGHT
VEHICLE_INSTANCE0 = 1_000_000  # instance ids of traffic vehicles start here


class Traffic:
    def __init__(
        self, layout: RoadLayout, ground: Ground, seed: int, rate_hz: float, sensor_range: float
    ):
        self.layout = layout
        self.ground = ground
        self.dt = 1.0 / rate_hz
        self.rng = np.random.default_rng([seed, 0x7A])
        self.lane_changes = layout.style == "highway"
        self.keep_radius = sensor_range + 60.0
        self.spawn_radius = sensor_range + 15.0
        self.road = NearRoad(network=layout.network, np_random=np.random.default_rng([seed, 0x7B]))
        self._radius: dict = {}
        self._succ: dict = {}
        self._route_lane: dict = {}
        self.time = 0.0
        self.next_id = 0
        net = layout.network
        a, b, _ = layout.route[0]
        lanes = net.graph[a][b]
        lane_id = len(lanes) // 2 if len(lanes) > 2 else len(lanes) - 1
        lane = lanes[lane_id]
        pos, heading = lane_points(lane, layout.start_s)
        self.ego = Car(
            self.road, pos.copy(), float(heading), layout.ego_speed, (a, b, lane_id),
            layout.ego_speed, [tuple(r) for r in layout.route], CAR, self,
        )  # fmt: skip
        self.ego.traffic_id = -1
        self.road.vehicles.append(self.ego)
        self._spawn_table()
        self._traffic_in_view()
        self._populate(initial=True)
        self.pedestrians = Pedestrians(layout, np.random.default_rng([seed, 0x7C]))
        self.snapshot = self._state()

    # ---- road graph caches ------------------------------------------------------------------

    def radius(self, road: tuple[str, str]) -> float:
        if road not in self._radius:
            lanes = self.layout.network.graph[road[0]][road[1]]
            self._radius[road] = min(lane_radius(lane) for lane in lanes)
        return self._radius[road]

    def successors(self, road: tuple[str, str]) -> list[str]:
        if road not in self._succ:
            self._succ[road] = successors(self.layout.network, road)
        return self._succ[road]

    def route_lane(self, a: str, b: str, c: str) -> int | None:
        """The lane of road (a, b) whose end is nearest a lane start of road (b, c) (None: a
        single lane, or one as near as another)."""
        key = (a, b, c)
        if key not in self._route_lane:
            lanes = self.layout.network.graph[a][b]
            nxt = self.layout.network.graph.get(b, {}).get(c, [])
            best = None
            if len(lanes) > 1 and nxt:
                starts = np.array([lane_points(n, 0.0)[0] for n in nxt])
                ends = np.array([lane_points(ln, ln.length)[0] for ln in lanes])
                gap = np.linalg.norm(ends[:, None] - starts[None], axis=2).min(axis=1)
                order = np.argsort(gap, kind="stable")
                if gap[order[1]] > gap[order[0]] + 0.5:
                    best = int(order[0])
            self._route_lane[key] = best
        return self._route_lane[key]

    def extend_route(self, car: Car) -> None:
        """Extend a traffic vehicle's route by a random next road (none at a dead end)."""
        a, b, _ = car.route[-1] if car.route else car.target_lane_index
        if not car.route:
            car.route.append((a, b, None))
        nxt = self.successors((a, b))
        if nxt:
            c = nxt[int(self.rng.integers(len(nxt)))]
            car.route.append((b, c, None))

    # ---- population -------------------------------------------------------------------------

    def _spawn_table(self) -> None:
        rows = []
        for (a, b, i), lane in self.layout.lanes():
            if lane.length < 20 or (a, b, i) in self.layout.no_markings:
                continue
            s = np.arange(8.0, lane.length - 8.0, 9.0)
            if not len(s):
                continue
            xy, h = lane_points(lane, s)
            for k in range(len(s)):
                rows.append((a, b, i, s[k], xy[k, 0], xy[k, 1], h[k]))
        self.spawn_roads = [(r[0], r[1], r[2]) for r in rows]
        self.spawn_xy = np.array([[r[4], r[5]] for r in rows]).reshape(-1, 2)
        self.spawn_h = np.array([r[6] for r in rows])
        x0, y0, x1, y1 = self.layout.extent
        inside = (self.spawn_xy[:, 0] > x0 + 20) & (self.spawn_xy[:, 0] < x1 - 20)
        inside &= (self.spawn_xy[:, 1] > y0 + 20) & (self.spawn_xy[:, 1] < y1 - 20)
        self.spawn_ok = inside

    def _populate(self, initial: bool) -> None:
        ego_xy = self.ego.position
        traffic = [v for v in self.road.vehicles if v is not self.ego]
        for v in traffic:
            if np.linalg.norm(v.position - ego_xy) > self.keep_radius + 20 or v.crashed:
                self.road.vehicles.remove(v)
        need = self.layout.traffic_count - (len(self.road.vehicles) - 1)
        if need <= 0:
            return
        d = np.linalg.norm(self.spawn_xy - ego_xy, axis=1)
        lo = 12.0 if initial else self.spawn_radius
        cand = np.flatnonzero(self.spawn_ok & (d > lo) & (d < self.keep_radius))
        if not len(cand):
            return
        cand = cand[self.rng.permutation(len(cand))]
        others = np.array([v.position for v in self.road.vehicles])
        for k in cand:
            if need <= 0:
                break
            if np.min(np.linalg.norm(others - self.spawn_xy[k], axis=1)) < 14.0:
                continue
            self._spawn(int(k))
            others = np.vstack([others, self.spawn_xy[k]])
            need -= 1

    def _spawn(self, k: int, label: int | None = None, cruise: float | None = None) -> None:
        """A vehicle at spawn point k (a random type and cruise speed unless given)."""
        a, b, i = self.spawn_roads[k]
        if label is None:
            u = self.rng.random()
            if self.layout.style == "highway":
                label = CAR if u < 0.75 else (TRUCK if u < 0.95 else BUS)
            else:
                label = CAR if u < 0.88 else (TRUCK if u < 0.95 else BUS)
        if cruise is None:
            lo_speed, hi_speed = self.layout.traffic_speed
            cruise = float(self.rng.uniform(lo_speed, hi_speed)) * (0.85 if label != CAR else 1.0)
        car = Car(
            self.road, self.spawn_xy[k].copy(), float(self.spawn_h[k]), cruise, (a, b, i), cruise,
            [(a, b, None)], label, self,
        )  # fmt: skip
        car.traffic_id = self.next_id
        self.next_id += 1
        self.road.vehicles.append(car)

    def _traffic_in_view(self) -> None:
        """Start with cars in sight: one ahead in the ego's lane (a little faster, so it does
        not hold the ego up) and one coming the other way, where the road has room."""
        ego = self.ego
        fwd = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        rel = self.spawn_xy - ego.position
        along = rel @ fwd
        across = rel @ np.array([-fwd[1], fwd[0]])
        turn = np.abs((self.spawn_h - ego.heading + np.pi) % (2 * np.pi) - np.pi)
        ahead = (along > 25) & (along < 60) & (np.abs(across) < 2.0) & (turn < 0.4)
        oncoming = (along > 20) & (along < 70) & (np.abs(across) < 9.0) & (turn > 2.7)
        for mask, cruise in ((ahead, self.layout.ego_speed * 1.1), (oncoming, None)):
            cand = np.flatnonzero(mask & self.spawn_ok)
            if len(cand):
                self._spawn(int(cand[self.rng.integers(len(cand))]), CAR, cruise)

    # ---- stepping ---------------------------------------------------------------------------

    def _state(self) -> dict:
        vs = [v for v in self.road.vehicles if v is not self.ego]
        return {
            "time": self.time,
            "ego": (
                float(self.ego.position[0]),
                float(self.ego.position[1]),
                float(self.ego.heading),
            ),
            "id": np.array([v.traffic_id for v in vs], dtype=np.int64),
            "label": np.array([v.label for v in vs], dtype=np.uint16),
            "x": np.array([v.position[0] for v in vs]),
            "y": np.array([v.position[1] for v in vs]),
            "yaw": np.array([v.heading for v in vs]),
        }

    def step(self) -> tuple[dict, dict]:
        """Advance one sweep; the states at its start and end (same vehicles in both)."""
        self._populate(initial=False)
        start = self._state()
        self.road.refresh()
        for v in self.road.vehicles:
            v.act()
        for v in self.road.vehicles:
            v.step(self.dt)
        self.time += self.dt
        end = self._state()
        return start, end

    def sensor_pose(self, state: dict, mount_height: float) -> np.ndarray:
        x, y, yaw = state["ego"]
        rot = self.ground.frame(x, y, yaw)
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = np.array([x, y, float(self.ground.height(x, y))]) + rot[:, 2] * mount_height
        return pose

    def objects_between(self, start: dict, end: dict) -> DynamicObjects:
        """The moving objects near the ego at the sweep's start and end."""
        ex0, ey0, _ = start["ego"]
        peds = self.pedestrians.near(np.array([ex0, ey0]), self.spawn_radius)
        n_ped = len(peds)
        x = np.stack([start["x"], end["x"]])
        y = np.stack([start["y"], end["y"]])
        yaw = np.stack([start["yaw"], end["yaw"]])
        lift = np.zeros(len(start["x"]) + n_ped)
        if n_ped:
            px, py, pyaw = self.pedestrians.at(start["time"] + np.array([0.0, self.dt]), peds)
            x, y, yaw = np.hstack([x, px]), np.hstack([y, py]), np.hstack([yaw, pyaw])
            lift[len(start["x"]) :] = SIDEWALK_LIFT  # they walk on the curb-high sidewalk
        return DynamicObjects(
            label=np.concatenate([start["label"], np.full(n_ped, PEDESTRIAN, np.uint16)]),
            instance=np.concatenate(
                [
                    (VEHICLE_INSTANCE0 + start["id"]).astype(np.uint32),
                    self.pedestrians.instance[peds],
                ]
            ),
            x=x,
            y=y,
            z=self.ground.height(x, y) + lift,
            yaw=yaw,
        )


PEDESTRIAN_INSTANCE0 = 2_000_000  # instance ids of pedestrians start here


class Pedestrians:
    """People walking to and fro along sidewalk paths (polylines of equal vertex count)."""

    def __init__(self, layout: RoadLayout, rng: np.random.Generator):
        paths, lengths = [], []
        m = 24
        for e in layout.edges:
            if e.kind != "curb" or e.s1 - e.s0 < 20:
                continue
            for _ in range(int(rng.poisson((e.s1 - e.s0) / 30.0))):
                length = float(min(e.s1 - e.s0 - 2, rng.uniform(15, 50)))
                s0 = float(rng.uniform(e.s0 + 1, e.s1 - 1 - length))
                d = float(rng.uniform(0.6, max(0.7, layout.sidewalk_width - 0.6)))
                s = np.linspace(s0, s0 + length, m)
                xy, _ = lane_points(e.lane, s, e.side * (e.offset + d))
                paths.append(xy)
                lengths.append(float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()))
        k = len(paths)
        self.paths = np.array(paths).reshape(k, m, 2)
        self.length = np.array(lengths)
        self.phase = rng.uniform(0, 2, k)  # position in the to-and-fro cycle, in path lengths
        self.speed = rng.uniform(1.1, 1.6, k)
        self.center = self.paths.mean(1) if k else np.zeros((0, 2))
        self.extent = (
            np.linalg.norm(self.paths - self.center[:, None], axis=2).max(1) if k else np.zeros(0)
        )
        self.instance = PEDESTRIAN_INSTANCE0 + np.arange(k, dtype=np.uint32)

    def near(self, point: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the pedestrians whose path comes within `radius` of a point."""
        if not len(self.length):
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.linalg.norm(self.center - point, axis=1) < radius + self.extent)

    def at(self, times: np.ndarray, sel: np.ndarray):
        """(x, y, yaw), each (S, len(sel)), of pedestrians `sel` at S times."""
        times = np.asarray(times, dtype=np.float64)[:, None]
        cycle = (self.phase[sel] + self.speed[sel] * times / self.length[sel]) % 2.0
        u = np.where(cycle < 1, cycle, 2 - cycle)  # 0..1 along the path, to and fro
        m = self.paths.shape[1]
        f = u * (m - 1)
        i = np.minimum(f.astype(np.int64), m - 2)
        w = (f - i)[..., None]
        p0, p1 = self.paths[sel[None, :], i], self.paths[sel[None, :], i + 1]
        xy = p0 + w * (p1 - p0)
        d = (p1 - p0) * np.where(cycle < 1, 1.0, -1.0)[..., None]
        return xy[..., 0], xy[..., 1], np.arctan2(d[..., 1], d[..., 0])
