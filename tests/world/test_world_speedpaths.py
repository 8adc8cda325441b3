"""generate-world's fast paths: the LiDAR's culls of moving-object tests drop only misses."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from bevbuild.carla_tags import BUS, CAR, PEDESTRIAN, TRUCK
from bevbuild.recipe import SensorConfig


def _tilted_poses() -> tuple[np.ndarray, np.ndarray]:
    """A sweep on a slope (3° pitch, 2° roll) that moves 1.2 m and turns 2° in it."""
    pose0 = np.eye(4)
    pose0[:3, :3] = Rotation.from_euler("zyx", [0.4, -0.052, 0.035]).as_matrix()
    pose0[:3, 3] = [812.3, -240.7, 11.8]
    pose1 = pose0.copy()
    pose1[:3, :3] = Rotation.from_euler("zyx", [0.435, -0.05, 0.03]).as_matrix()
    pose1[:3, 3] += pose0[:3, 0] * 1.2
    return pose0, pose1


def test_the_column_cull_drops_only_columns_none_of_whose_rays_hit():
    """Every (object, column) pair the plane test drops has no ray hitting the object's
    boxes (all of the column's beams tested, on a tilted, moving sensor), with objects all
    around, alongside the sensor included."""
    from bevbuild.world.lidar import Lidar

    lidar = Lidar(SensorConfig(channels=32, azimuth_steps=256))
    pose0, pose1 = _tilted_poses()
    rays, origin, rot = lidar.rays(pose0, pose1)
    rng = np.random.default_rng(7)
    k = 60
    labels = rng.choice([CAR, TRUCK, BUS, PEDESTRIAN], k).astype(np.uint16)
    bearing = rng.uniform(-np.pi, np.pi, k)
    dist = np.concatenate([rng.uniform(2.0, 5.0, 20), rng.uniform(5.0, 40.0, k - 20)])
    x = pose0[0, 3] + dist * np.cos(bearing)
    y = pose0[1, 3] + dist * np.sin(bearing)
    z0 = pose0[2, 3] - 1.8 + rng.uniform(-0.6, 0.6, k)
    yaw = rng.uniform(-np.pi, np.pi, k)

    steps, ch = 256, 32
    kk = np.repeat(np.arange(k), steps)  # every pair
    cc = np.tile(np.arange(steps), k)
    cos, sin = np.cos(yaw[kk]), np.sin(yaw[kk])
    meets = lidar._fan_meets(cc, x[kk], y[kk], z0[kk], cos, sin, labels[kk], origin, rot)
    assert 0.05 < meets.mean() < 0.5  # the cull drops most pairs, not all

    r6 = rays.T.astype(np.float64)
    col_rays = (cc[:, None] * ch + np.arange(ch)).reshape(-1)  # each pair's whole column
    pair = np.repeat(np.arange(len(kk)), ch)
    hit_any = np.zeros(len(kk), bool)
    for lab in (CAR, TRUCK, BUS, PEDESTRIAN):
        sel = labels[kk][pair] == lab
        best = lidar._nearest_box(
            r6[:, col_rays[sel]], pair[sel], x[kk], y[kk], z0[kk], cos, sin, lab
        )
        np.logical_or.at(hit_any, pair[sel], np.isfinite(best))
    assert hit_any.sum() > 500  # the objects are seen ...
    assert not (hit_any & ~meets).any()  # ... and never by a column the test dropped


def test_moving_hits_do_not_depend_on_the_column_cull(monkeypatch):
    """A town's sweeps: the moving-object hits with the plane test and with it switched off
    (every candidate column tested) are the same, bit for bit."""
    from bevbuild.recipe import SequenceSpec
    from bevbuild.world.lidar import Lidar, StaticScene
    from bevbuild.world.sequence import build_world
    from bevbuild.world.traffic import Traffic

    sensor = SensorConfig(channels=16, azimuth_steps=256)
    spec = SequenceSpec(name="t", scenario="town", seed=3, frames=20)
    layout, ground, mesh = build_world(spec, sensor)
    static = StaticScene(mesh)
    traffic = Traffic(layout, ground, 3, sensor.rate_hz, sensor.max_range_m)
    lidar = Lidar(sensor)
    moving = 0
    for _ in range(20):
        start, end = traffic.step()
        pose0, pose1 = (traffic.sensor_pose(s, sensor.mount_height_m) for s in (start, end))
        objects = traffic.objects_between(start, end)
        rays, origin, rot = lidar.rays(pose0, pose1)
        t_static, _ = static.cast(rays)
        culled, every = t_static.copy(), t_static.copy()
        got = lidar._hit_moving(rays, origin, rot, objects, culled)
        with monkeypatch.context() as m:
            m.setattr(Lidar, "_fan_meets", lambda self, cc, *a: np.ones(len(cc), bool))
            want = lidar._hit_moving(rays, origin, rot, objects, every)
        assert np.array_equal(culled.view(np.uint32), every.view(np.uint32))
        assert (got is None) == (want is None)
        if got is not None:
            assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
            moving += len(got[0])
    assert moving > 100


def test_a_lanes_box_holds_every_position_on_the_lane():
    """NearRoad skips vehicles outside a lane's box: every position highway-env's on_lane
    (margin 1 m, as neighbour_vehicles asks) accepts is inside it, on straight, sine and
    circular lanes (a town's and the racetrack's)."""
    from bevbuild.world.roads import build_layout
    from bevbuild.world.vehicles import NearRoad

    rng = np.random.default_rng(3)
    kinds, boxed = set(), 0
    for scenario in ("town", "racetrack"):
        layout = build_layout(scenario, 2, 10.0, 120.0)
        road = NearRoad(network=layout.network, np_random=np.random.default_rng(0))
        for _, lane in layout.lanes():
            low, high = road.lane_box(lane)
            kinds.add(type(lane).__name__)
            boxed += bool(np.isfinite(low).all())
            s = rng.uniform(-8.0, lane.length + 8.0, 300)
            lateral = rng.uniform(-lane.width / 2 - 2.0, lane.width / 2 + 2.0, 300)
            on = np.array([lane.position(a, b) for a, b in zip(s, lateral, strict=True)])
            accepted = np.array([lane.on_lane(p, margin=1) for p in on])
            assert accepted.any()
            assert ((on[accepted] >= low) & (on[accepted] <= high)).all()
    assert {"StraightLane", "CircularLane"} <= kinds
    assert boxed > 10


def test_neighbours_are_highway_envs_own():
    """NearRoad's neighbour search (lane boxes, coordinates computed once a step) finds the
    same front and rear vehicles as highway-env's Road.neighbour_vehicles, which projects every
    vehicle onto the lane (the perception radius lifted), on every lane next to each vehicle."""
    from highway_env.road.road import Road

    from bevbuild.recipe import SequenceSpec
    from bevbuild.world.sequence import build_world
    from bevbuild.world.traffic import Traffic

    spec = SequenceSpec(name="h", scenario="highway", seed=4, frames=30)
    layout, ground, _ = build_world(spec, SensorConfig(channels=4, azimuth_steps=16))
    traffic = Traffic(layout, ground, 4, 10.0, 80.0)
    road = traffic.road
    road.PERCEPTION = np.inf
    checked = found = 0
    for _ in range(30):
        traffic.step()
        road.refresh()
        for v in road.vehicles:
            for lane_index in {v.lane_index, *road.network.side_lanes(v.lane_index)}:
                got = road.neighbour_vehicles(v, lane_index)
                want = Road.neighbour_vehicles(road, v, lane_index)
                assert got[0] is want[0] and got[1] is want[1]
                checked += 1
                found += (got[0] is not None) + (got[1] is not None)
    assert checked > 500 and found > 200


def test_moving_hits_equal_every_ray_against_every_object_on_sloping_ground():
    """On the rolling ground the sensor tilts with the road: the culled intersection of the
    moving boxes equals testing every ray of the sweep against every object near it."""
    from bevbuild.recipe import SequenceSpec
    from bevbuild.world.lidar import Lidar, StaticScene
    from bevbuild.world.sequence import build_world
    from bevbuild.world.traffic import Traffic

    spec = SequenceSpec(name="slope", scenario="town", seed=1, frames=40)
    sensor = SensorConfig(channels=32, azimuth_steps=512)
    layout, ground, mesh = build_world(spec, sensor)
    static, lidar = StaticScene(mesh), Lidar(sensor)
    traffic = Traffic(layout, ground, 1, 10, 80)
    a = lidar.column_time / lidar.period
    col = np.repeat(np.arange(sensor.azimuth_steps), sensor.channels)
    hits = tilted = 0
    for _ in range(spec.frames):
        s, e = traffic.step()
        p0, p1 = traffic.sensor_pose(s, 1.8), traffic.sensor_pose(e, 1.8)
        tilted += abs(p0[2, 0]) > 0.005  # the sensor's forward axis pitched by > 0.3°
        objects = traffic.objects_between(s, e)
        rays, origin, rot = lidar.rays(p0, p1)
        t_static, _ = static.cast(rays)
        t_culled = t_static.copy()
        lidar._hit_moving(rays, origin, rot, objects, t_culled)
        best = np.full(len(rays), np.inf)
        r6 = rays.T.astype(np.float64)
        dyaw = (objects.yaw[1] - objects.yaw[0] + np.pi) % (2 * np.pi) - np.pi
        for k in range(len(objects.label)):
            x = objects.x[0, k] + a[col] * (objects.x[1, k] - objects.x[0, k])
            y = objects.y[0, k] + a[col] * (objects.y[1, k] - objects.y[0, k])
            z = objects.z[0, k] + a[col] * (objects.z[1, k] - objects.z[0, k])
            yaw = objects.yaw[0, k] + a[col] * dyaw[k]
            every = np.arange(len(rays))
            lab = int(objects.label[k])
            best = np.minimum(
                best, lidar._nearest_box(r6, every, x, y, z, np.cos(yaw), np.sin(yaw), lab)
            )
        better = best < np.minimum(t_static.astype(np.float64), sensor.max_range_m)
        t_every = t_static.copy()
        t_every[better] = best[better]
        hits += int(better.sum())
        np.testing.assert_array_equal(t_culled, t_every)
    assert hits > 1000 and tilted > 0  # objects were hit, from a tilted sensor
