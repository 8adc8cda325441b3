"""generate-world: the procedural world, its LiDAR, the logs it writes, and the command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bevbuild.cli import main
from bevbuild.logs import LogReader, validate_log
from bevbuild.recipe import SensorConfig, SequenceSpec, load_recipe
from bevbuild.taxonomy import Taxonomy
from bevbuild.workspace import Workspace
from bevbuild.world import generate_sequence, generate_world

CARLA = {c.name: c.id for c in Taxonomy.load("carla").classes}
TOWN_CLASSES = [
    "road",
    "road marking",
    "sidewalk",
    "building",
    "vegetation",
    "pole",
    "terrain",
    "car",
]
TINY = SensorConfig(channels=8, azimuth_steps=128)


def label_counts(path: Path) -> dict[str, int]:
    return json.loads((path / "meta.json").read_text())["world"]["label_points"]


def labels_in(log: LogReader) -> set[int]:
    seen: set[int] = set()
    for i in range(0, len(log), 10):
        seen |= set(np.unique(log[i].label).tolist())
    return seen


def tiny(tmp_path, scenario="racetrack", seed=5, frames=12, sensor=TINY, name=None) -> Path:
    path = tmp_path / (name or f"{scenario}-{seed}")
    generate_sequence(
        SequenceSpec(name=path.name, scenario=scenario, seed=seed, frames=frames), sensor, path
    )
    return path


def test_the_world_tags_are_the_ids_of_the_carla_table():
    """bevbuild/carla_tags.py, the code's one spelling of CARLA's tag ids, agrees with
    taxonomy/carla.toml name by name (the CARLA importer reads its ground tags from there)."""
    from bevbuild import carla_tags as tags
    from bevbuild.importers import carla as carla_importer

    names = [n for n in vars(tags) if n.isupper() and isinstance(getattr(tags, n), int)]
    assert len(names) == 19
    for name in names:
        assert getattr(tags, name) == CARLA[name.lower().replace("_", " ")], name
    assert carla_importer.GROUND_TAGS == tuple(
        CARLA[n] for n in ("road", "sidewalk", "terrain", "road marking", "ground")
    )


# ---- the shared town sequence ------------------------------------------------------------


def test_town_log_is_a_valid_log_with_every_town_class(town_log):
    assert validate_log(town_log) == []
    log = LogReader(town_log)
    assert len(log) == 300 and log.has_poses
    assert np.allclose(log.timestamps, np.arange(300) / 10.0)
    present = labels_in(log)
    for name in TOWN_CLASSES:
        assert CARLA[name] in present, name
    meta = log.meta
    assert meta["source"] == "procedural" and meta["taxonomy"] == "carla"
    assert meta["generator"]["scenario"] == "town" and meta["generator"]["frames"] == 300
    assert (town_log / "topdown.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_ego_drives_a_route_with_turns_at_town_speeds(town_log):
    poses = LogReader(town_log).poses
    xy = poses[:, :2, 3]
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    speed = step * 10.0
    assert 7.0 < speed.mean() < 14.0
    assert speed.max() < 15.0
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert np.abs(np.diff(yaw)).sum() > math.radians(150)  # turns at intersections, curves
    # the sensor rides 1.8 m above rolling ground: height varies, the pitch follows the slope
    assert np.ptp(poses[:, 2, 3]) > 0.3
    pitch = np.arcsin(-poses[:, 2, 0])
    assert 0.002 < np.abs(pitch).max() < math.atan(0.06)


def test_points_lie_on_the_world_with_the_label_of_the_surface_they_hit(town_log):
    """Independent of the ray casting: static points, moved to the world by the ground-truth
    pose, lie on the regenerated mesh, and their labels are those of the nearest triangle."""
    from bevbuild.open3d_loader import open3d
    from bevbuild.world.ground import Ground
    from bevbuild.world.roads import build_layout
    from bevbuild.world.sequence import build_static_world

    o3d = open3d()
    log = LogReader(town_log)
    gen = log.meta["generator"]
    sensor = SensorConfig(**gen["sensor"])
    layout = build_layout(
        "town", gen["seed"], gen["frames"] / sensor.rate_hz, sensor.max_range_m + 40
    )
    mesh = build_static_world(layout, Ground(gen["seed"]), gen["seed"])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))
    for i in (0, 150, 299):
        f = log[i]
        static = f.instance < 1_000_000
        world = f.xyz[static] @ f.pose[:3, :3].T + f.pose[:3, 3]
        closest = scene.compute_closest_points(o3d.core.Tensor(world.astype(np.float32)))
        dist = np.linalg.norm(closest["points"].numpy() - world, axis=1)
        assert np.percentile(dist, 99) < 0.04  # range noise is 1 cm
        same = mesh.label[closest["primitive_ids"].numpy()] == f.label[static]
        assert same.mean() > 0.99
        inst = mesh.instance[closest["primitive_ids"].numpy()] == f.instance[static]
        assert inst.mean() > 0.99


def test_kiss_icp_tracks_the_town_within_one_percent(town_log):
    """Acceptance: KISS-ICP on the non-ground points of 300 town frames, relative translation
    error (KITTI style, segments of 50-200 m) below 1 % of the ground truth."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    log = LogReader(town_log)
    config = load_config(None)
    config.data.max_range = 80.0
    config.data.min_range = 1.0
    config.data.deskew = False  # the sweeps are motion compensated
    config.mapping.voxel_size = 1.0
    odometry = KissICP(config)
    ground = [CARLA[n] for n in ("road", "road marking", "sidewalk", "terrain", "ground")]
    estimate = []
    for f in log:
        keep = ~np.isin(f.label, ground)
        odometry.register_frame(f.xyz[keep].astype(np.float64), f.t[keep].astype(np.float64))
        estimate.append(odometry.last_pose.copy())
    estimate = np.array(estimate)
    truth = np.linalg.inv(log.poses[0]) @ log.poses
    travelled = np.concatenate(
        [[0], np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))]
    )
    errors = []
    for length in (50.0, 100.0, 150.0, 200.0):
        for i in range(0, len(truth), 5):
            j = int(np.searchsorted(travelled, travelled[i] + length))
            if j >= len(truth):
                break
            rel_true = np.linalg.inv(truth[i]) @ truth[j]
            rel_est = np.linalg.inv(estimate[i]) @ estimate[j]
            errors.append(np.linalg.norm((np.linalg.inv(rel_true) @ rel_est)[:3, 3]) / length)
    assert len(errors) > 50
    assert 100 * np.mean(errors) < 1.0


# ---- the sensor ---------------------------------------------------------------------------


def test_raw_sweeps_follow_the_beam_pattern_and_firing_times(tmp_path):
    """Without motion compensation each point is on its beam: elevation one of the channels,
    azimuth that of the column firing at its time t (clockwise from behind), range in limits."""
    sensor = SensorConfig(
        channels=16, azimuth_steps=256, motion_compensated=False, range_noise_m=0.0
    )
    log = LogReader(tiny(tmp_path, frames=3, sensor=sensor))
    f = log[1]
    r = np.linalg.norm(f.xyz, axis=1)
    assert 0.5 < r.min() and r.max() < sensor.max_range_m
    elevation = np.degrees(np.arcsin(f.xyz[:, 2] / r))
    beams = np.linspace(-24.9, 2.0, 16)
    assert np.abs(elevation[:, None] - beams[None]).min(1).max() < 1e-3
    column = np.rint(f.t * sensor.rate_hz * sensor.azimuth_steps)
    assert np.allclose(f.t * sensor.rate_hz * sensor.azimuth_steps, column, atol=1e-3)
    assert 0 <= f.t.min() and f.t.max() < 0.1
    expected = np.pi - 2 * np.pi * column / sensor.azimuth_steps
    azimuth = np.arctan2(f.xyz[:, 1], f.xyz[:, 0])
    assert np.abs(np.angle(np.exp(1j * (azimuth - expected)))).max() < 1e-3
    assert np.all(np.diff(f.t) >= 0)  # ordered by firing time
    assert len(f) <= 16 * 256


def test_compensated_and_raw_sweeps_see_the_same_world(tmp_path):
    """The same sweep either way: raw points moved by the per-column pose equal compensated
    points moved by the sweep's pose (the sensor moves ~1 m within a sweep)."""
    from bevbuild.world.lidar import Lidar

    base = {"channels": 8, "azimuth_steps": 128, "range_noise_m": 0.0}
    comp = LogReader(tiny(tmp_path, frames=4, sensor=SensorConfig(**base), name="comp"))
    raw = LogReader(
        tiny(tmp_path, frames=4, sensor=SensorConfig(**base, motion_compensated=False), name="raw")
    )
    lidar = Lidar(SensorConfig(**base))
    for i in (1, 2):
        a, b = comp[i], raw[i]
        assert np.array_equal(a.label, b.label) and np.array_equal(a.t, b.t)
        origin, rot = lidar.column_poses(raw.poses[i], raw.poses[i + 1])
        col = np.rint(b.t * 10 * 128).astype(int)
        raw_world = np.einsum("nij,nj->ni", rot[col], b.xyz) + origin[col]
        comp_world = a.xyz @ comp.poses[i][:3, :3].T + comp.poses[i][:3, 3]
        assert np.abs(raw_world - comp_world).max() < 2e-3
        moved = np.linalg.norm(raw.poses[i + 1][:3, 3] - raw.poses[i][:3, 3])
        assert np.abs(b.xyz - a.xyz).max() > 0.3 * moved


def test_dropout_drops_that_share_of_returns(tmp_path):
    full = LogReader(tiny(tmp_path, frames=4, name="full"))
    half = LogReader(
        tiny(
            tmp_path,
            frames=4,
            name="half",
            sensor=SensorConfig(channels=8, azimuth_steps=128, dropout=0.5),
        )
    )
    n_full = sum(len(f) for f in full)
    n_half = sum(len(f) for f in half)
    assert 0.45 < n_half / n_full < 0.55


def test_moving_objects_hit_exactly_where_they_are_when_each_ray_fires():
    """Against a brute-force reference: for every column, a RaycastingScene of all moving
    objects' meshes posed at that column's firing time, cast with all of its rays (no
    culling, no analytic boxes)."""
    from bevbuild.open3d_loader import open3d
    from bevbuild.world.bodies import SIZE, vehicle_template
    from bevbuild.world.ground import Ground
    from bevbuild.world.lidar import Lidar, StaticScene
    from bevbuild.world.roads import build_layout
    from bevbuild.world.sequence import build_static_world
    from bevbuild.world.traffic import Traffic

    o3d = open3d()
    sensor = SensorConfig(channels=16, azimuth_steps=128, range_noise_m=0.0)
    layout = build_layout("town", 3, 5.0, 120.0)
    ground = Ground(3)
    static = StaticScene(build_static_world(layout, ground, 3))
    traffic = Traffic(layout, ground, 3, 10.0, sensor.max_range_m)
    lidar = Lidar(sensor)
    moving_hits = 0
    for frame in range(12):
        start, end = traffic.step()
        if frame % 4 != 3:
            continue
        pose0, pose1 = (traffic.sensor_pose(s, 1.8) for s in (start, end))
        objects = traffic.objects_between(start, end)
        sweep = lidar.scan(static, pose0, pose1, objects, np.random.default_rng(0))

        origin, rot = lidar.column_poses(pose0, pose1)
        dirs = np.einsum("kij,kcj->kci", rot, lidar.dirs.astype(np.float64))
        rays = np.concatenate([np.repeat(origin[:, None], 16, 1), dirs], 2).reshape(-1, 6)
        t_static, prim = static.cast(rays.astype(np.float32))
        ref_t = t_static.astype(np.float64)
        ref_label = static.mesh.label.take(prim, mode="clip").astype(np.int64)
        templates = {lab: vehicle_template(lab) for lab in SIZE}
        for c in range(128):
            a = lidar.column_time[c] / lidar.period
            x = objects.x[0] + a * (objects.x[1] - objects.x[0])
            y = objects.y[0] + a * (objects.y[1] - objects.y[0])
            z = objects.z[0] + a * (objects.z[1] - objects.z[0])
            dyaw = np.angle(np.exp(1j * (objects.yaw[1] - objects.yaw[0])))
            yaw = objects.yaw[0] + a * dyaw
            scene = o3d.t.geometry.RaycastingScene()
            for k in range(len(x)):
                v, t = templates[int(objects.label[k])]
                cs, sn = np.cos(yaw[k]), np.sin(yaw[k])
                world = np.stack(
                    [
                        x[k] + cs * v[:, 0] - sn * v[:, 1],
                        y[k] + sn * v[:, 0] + cs * v[:, 1],
                        z[k] + v[:, 2],
                    ],
                    1,
                )
                scene.add_triangles(
                    o3d.core.Tensor(world.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32))
                )
            out = scene.cast_rays(o3d.core.Tensor(rays[c * 16 : (c + 1) * 16].astype(np.float32)))
            t_dyn = out["t_hit"].numpy()
            geo = out["geometry_ids"].numpy()
            closer = t_dyn < ref_t[c * 16 : (c + 1) * 16]
            ref_t[c * 16 : (c + 1) * 16][closer] = t_dyn[closer]
            ref_label[c * 16 : (c + 1) * 16][closer] = objects.label[geo[closer]]
        keep = (ref_t < sensor.max_range_m) & (ref_t > 0.5)
        assert keep.sum() == len(sweep.xyz)
        assert np.array_equal(ref_label[keep], sweep.label)
        world = rays[keep, :3] + rays[keep, 3:] * ref_t[keep, None]
        assert np.abs(world - (sweep.xyz @ pose0[:3, :3].T + pose0[:3, 3])).max() < 2e-3
        moving_hits += int((sweep.instance >= 1_000_000).sum())
    assert moving_hits > 20


def test_moving_vehicles_are_seen_where_they_are_at_their_time(town_log):
    """A moving vehicle's points, in the world, travel with it: from sweep to sweep its
    points' centre moves at a road speed, while parked cars stay put."""
    log = LogReader(town_log)
    tracks: dict[int, list] = {}
    for i in range(0, 60):
        f = log[i]
        world = f.xyz @ f.pose[:3, :3].T + f.pose[:3, 3]
        for inst in np.unique(f.instance[f.label == CARLA["car"]]):
            pts = world[f.instance == inst]
            if len(pts) > 30:
                tracks.setdefault(int(inst), []).append((i, pts.mean(0)))
    moving = [t for k, t in tracks.items() if k >= 1_000_000 and len(t) > 10]
    parked = [t for k, t in tracks.items() if k < 1_000_000 and len(t) > 10]
    assert moving and parked
    for t in moving:
        frames = np.array([i for i, _ in t])
        c = np.array([p for _, p in t])
        speed = np.linalg.norm(c[-1, :2] - c[0, :2]) / ((frames[-1] - frames[0]) / 10)
        assert speed > 2.0
    for t in parked:
        c = np.array([p for _, p in t])
        assert np.linalg.norm(c[-1, :2] - c[0, :2]) < 3.0  # the visible side changes, not the car


# ---- scenarios ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [2, 9])
def test_other_towns_have_every_town_class_too(tmp_path, seed):
    sensor = SensorConfig(channels=16, azimuth_steps=256)
    counts = label_counts(tiny(tmp_path, "town", seed=seed, frames=20, sensor=sensor))
    for name in TOWN_CLASSES:
        assert counts.get(name, 0) > 0, name


def test_highway_has_road_markings_guard_rails_vegetation_and_vehicles(tmp_path):
    path = tiny(
        tmp_path, "highway", seed=3, frames=30, sensor=SensorConfig(channels=16, azimuth_steps=256)
    )
    assert validate_log(path) == []
    counts = label_counts(path)
    for name in ("road", "road marking", "guard rail"):
        assert counts.get(name, 0) > 0, name
    assert counts.get("vegetation", 0) + counts.get("terrain", 0) > 0
    assert sum(counts.get(n, 0) for n in ("car", "truck", "bus")) > 0
    poses = LogReader(path).poses
    speed = np.linalg.norm(poses[-1, :2, 3] - poses[0, :2, 3]) / 2.9
    assert 18.0 < speed < 31.0


@pytest.mark.parametrize("scenario", ["merge", "intersection", "roundabout", "racetrack", "exit"])
def test_highway_env_scenarios_make_valid_logs(tmp_path, scenario):
    path = tiny(tmp_path, scenario, seed=1, frames=20)
    assert validate_log(path) == []
    counts = label_counts(path)
    assert counts.get("road", 0) > 0 and counts.get("terrain", 0) + counts.get("vegetation", 0) > 0
    poses = LogReader(path).poses
    assert np.linalg.norm(poses[-1, :2, 3] - poses[0, :2, 3]) > 5.0


def test_highway_env_networks_are_used_unchanged(tmp_path):
    """The scenario's lanes are highway-env's own (turn-arounds are only added)."""
    from highway_env.envs.intersection_env import IntersectionEnv

    from bevbuild.world.roads import build_layout

    env = IntersectionEnv()
    ours = build_layout("intersection", 0, 10.0, 100.0).network
    for a, tos in env.road.network.graph.items():
        for b, lanes in tos.items():
            for i, lane in enumerate(lanes):
                mine = ours.graph[a][b][i]
                for s in (0.0, lane.length / 2, lane.length):
                    assert np.allclose(mine.position(s, 0), lane.position(s, 0))


def test_vectorised_lane_geometry_matches_highway_env():
    from bevbuild.world.lanes import lane_points
    from bevbuild.world.roads import build_layout

    layout = build_layout("town", 2, 10.0, 100.0)
    kinds = set()
    for _, lane in layout.lanes()[::7]:
        kinds.add(type(lane).__name__)
        s = np.linspace(0, lane.length, 5)
        for lat in (-1.0, 0.0, 1.3):
            xy, heading = lane_points(lane, s, lat)
            ref = np.array([lane.position(v, lat) for v in s])
            assert np.allclose(xy, ref, atol=1e-9)
            ref_h = np.array([lane.heading_at(v) for v in s])
            assert np.allclose(np.angle(np.exp(1j * (heading - ref_h))), 0, atol=1e-9)
    assert {"StraightLane", "SineLane", "CircularLane"} <= kinds


def test_town_network_has_no_dead_ends_and_the_route_is_continuous():
    from bevbuild.world.lanes import lane_points
    from bevbuild.world.roads import build_layout
    from bevbuild.world.routes import successors

    layout = build_layout("town", 4, 40.0, 120.0)
    net = layout.network
    for a, tos in net.graph.items():
        for b in tos:
            assert successors(net, (a, b)), (a, b)
    length = 0.0
    for (a, b, _), (c, d, _) in zip(layout.route, layout.route[1:], strict=False):
        assert b == c
        ends = [lane_points(lane, lane.length)[0] for lane in net.graph[a][b]]
        starts = [lane_points(lane, 0.0)[0] for lane in net.graph[c][d]]
        assert min(np.linalg.norm(e - s) for e in ends for s in starts) < 0.05
        length += net.graph[a][b][0].length
    assert length > 40.0 * 12.5


def test_ground_is_gentle_and_its_gradient_is_exact():
    from bevbuild.world.ground import Ground

    g = Ground(11)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-800, 800, (2, 2000))
    gx, gy = g.gradient(x, y)
    h = 1e-4
    assert np.allclose(gx, (g.height(x + h, y) - g.height(x - h, y)) / (2 * h), atol=1e-6)
    assert np.allclose(gy, (g.height(x, y + h) - g.height(x, y - h)) / (2 * h), atol=1e-6)
    grade = np.hypot(gx, gy)
    assert grade.max() <= 0.05 + 1e-9 and grade.mean() > 0.005


# ---- determinism, workers, the command -----------------------------------------------------


def recipe_file(tmp_path: Path, sequences: list[tuple[str, str, int]], frames=10, **sensor) -> Path:
    import tomli_w

    data = {
        "name": "w",
        "world": {
            "workers": 1,
            "sensor": {"channels": 8, "azimuth_steps": 96, **sensor},
            "sequences": [
                {"name": n, "scenario": sc, "seed": seed, "frames": frames}
                for n, sc, seed in sequences
            ],
        },
    }
    path = tmp_path / "w.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def log_bytes(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def test_same_seed_same_bytes_with_one_or_two_workers(tmp_path):
    recipe = load_recipe(recipe_file(tmp_path, [("a", "town", 7), ("b", "racetrack", 8)]))
    one, two = Workspace(tmp_path / "one"), Workspace(tmp_path / "two")
    first = generate_world(one, recipe, workers=1, progress=False)
    generate_world(two, recipe, workers=2, progress=False)
    assert [s["sequence"] for s in first] == ["a", "b"]
    for name in ("a", "b"):
        assert log_bytes(one.log(name)) == log_bytes(two.log(name))
        assert validate_log(one.log(name)) == []
    reseeded = recipe.world.sequences[0].model_copy(update={"seed": 70})
    generate_world(Workspace(tmp_path / "other"), recipe, sequences=[reseeded], progress=False)
    other = (tmp_path / "other" / "logs" / "a" / "points.parquet").read_bytes()
    assert other != (one.log("a") / "points.parquet").read_bytes()


def test_cli_builds_new_sequences_and_prints_a_table(tmp_path, capsys):
    recipe = recipe_file(tmp_path, [("r", "town", 1)])
    ws = tmp_path / "ws"
    rc = main(
        [
            "-w",
            str(ws),
            "-p",
            str(recipe),
            "generate-world",
            "--scenario",
            "roundabout",
            "--seed",
            "4",
            "--sequences",
            "2",
            "--frames",
            "6",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "roundabout-004" in out and "roundabout-005" in out and "frames" in out
    assert Workspace(ws).sequences() == ["roundabout-004", "roundabout-005"]
    assert LogReader(ws / "logs" / "roundabout-005").meta["generator"]["seed"] == 5
    assert len(LogReader(ws / "logs" / "roundabout-004")) == 6
    assert main(["validate", str(ws / "logs" / "roundabout-004")]) == 0


def test_cli_defaults_to_the_recipe_sequences(tmp_path, capsys):
    recipe = recipe_file(tmp_path, [("first", "town", 1), ("second", "exit", 2)], frames=5)
    ws = tmp_path / "ws"
    assert main(["generate-world", "-w", str(ws), "-p", str(recipe), "--sequences", "1", "-q"]) == 0
    assert Workspace(ws).sequences() == ["first"]
    assert main(["generate-world", "-w", str(ws), "-p", str(recipe), "--sequences", "3"]) == 2
    assert "--sequences" in capsys.readouterr().err


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize(
    "sensor",
    [{"channels": 0}, {"max_range_m": -5.0}, {"vertical_fov_deg": [5.0, -5.0]}, {"dropout": 1.0}],
)
def test_bad_sensor_is_a_one_line_error_and_nothing_is_written(tmp_path, capsys, sensor):
    recipe = recipe_file(tmp_path, [("a", "town", 1)], **sensor)
    ws = tmp_path / "ws"
    assert main(["-w", str(ws), "-p", str(recipe), "generate-world"]) == 2
    (key,) = sensor
    assert key in one_line_error(capsys)
    assert not ws.exists()


def test_unknown_scenario_is_a_one_line_error(tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["-w", str(ws), "generate-world", "--scenario", "moon"]) == 2
    line = one_line_error(capsys)
    assert "moon" in line and "town" in line
    recipe = recipe_file(tmp_path, [("a", "moon", 1)])
    assert main(["-w", str(ws), "-p", str(recipe), "generate-world"]) == 2
    assert "scenario" in one_line_error(capsys)
    assert not ws.exists()


def test_unwritable_workspace_is_a_one_line_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    recipe = recipe_file(tmp_path, [("a", "town", 1)])
    assert main(["-w", str(blocker / "ws"), "-p", str(recipe), "generate-world"]) == 2
    assert "cannot write" in one_line_error(capsys)


def test_a_failure_midway_leaves_nothing_half_written(tmp_path, monkeypatch):
    from bevbuild.world import lidar

    recipe = load_recipe(recipe_file(tmp_path, [("a", "town", 1), ("b", "town", 2)], frames=8))
    ws = Workspace(tmp_path / "ws")
    real = lidar.Lidar.finish
    calls = {"n": 0}

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 12:  # in the middle of the second sequence
            raise RuntimeError("boom")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(lidar.Lidar, "finish", failing)
    with pytest.raises(RuntimeError):
        generate_world(ws, recipe, workers=1, progress=False)
    assert ws.sequences() == ["a"]  # the finished one is complete, the other absent
    assert validate_log(ws.log("a")) == []
    assert sorted(p.name for p in ws.logs.iterdir()) == ["a"]


# ---- what a car can do, and a world with thickness -------------------------------------------


def _yaw_rate_and_lateral_accel(poses: np.ndarray, rate_hz: float = 10.0):
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    yaw_rate = np.abs(np.diff(yaw)) * rate_hz
    speed = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1) * rate_hz
    return yaw_rate, yaw_rate * speed


def test_the_ego_turns_and_changes_lanes_within_what_a_car_can_do(town_log):
    """docs/world.md: yaw rate at most 0.7 rad/s, lateral acceleration at most 4 m/s² (from
    the logged ground-truth poses; the ground's slope tilts the heading a little)."""
    from bevbuild.world.ground import Ground
    from bevbuild.world.roads import build_layout
    from bevbuild.world.traffic import Traffic

    yaw_rate, lateral = _yaw_rate_and_lateral_accel(LogReader(town_log).poses)
    assert yaw_rate.max() < 0.7 * 1.05 and lateral.max() < 4.0 * 1.05
    assert yaw_rate.max() > 0.3  # it does turn at junctions
    # a highway, where highway-env's lane changes asked for 30 m/s²: every vehicle, traffic too
    layout = build_layout("highway", 5, 25.0, 120.0)
    traffic = Traffic(layout, Ground(5), 5, 10.0, 80.0)
    states = [traffic.step()[0] for _ in range(250)]
    ids = set.intersection(*(set(s["id"].tolist()) for s in states[:60]))
    assert ids  # some vehicles stay in view for 6 s
    for vid in sorted(ids):
        rows = [(s["x"][s["id"] == vid][0], s["y"][s["id"] == vid][0], s["yaw"][s["id"] == vid][0])
                for s in states[:60]]  # fmt: skip
        x, y, yaw = np.array(rows).T
        rate = np.abs(np.diff(np.unwrap(yaw))) * 10.0
        speed = np.hypot(np.diff(x), np.diff(y)) * 10.0
        assert rate.max() < 0.7 + 1e-6 and (rate * speed).max() < 4.0 * 1.05, vid
    ego = np.array([s["ego"] for s in states])
    rate = np.abs(np.diff(np.unwrap(ego[:, 2]))) * 10.0
    speed = np.hypot(*np.diff(ego[:, :2], axis=0).T) * 10.0
    assert (rate * speed).max() < 4.0 * 1.05 and speed.mean() > 15.0


def _up_facing(mesh, label: int) -> np.ndarray:
    tri = mesh.vertices[mesh.triangles[mesh.label == label]].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1)
    return np.abs(normal[:, 2]) > 0.95 * area, area / 2


def test_highways_carry_structure_and_runs_have_thickness():
    """A highway's static world has delineators, lights, signs and a gantry or an overpass;
    its guard rails and walls are slabs (their tops have area: about length × thickness)."""
    from bevbuild.carla_tags import BRIDGE, GUARD_RAIL, POLE, TRAFFIC_SIGN, WALL
    from bevbuild.world.furniture import RUN_THICKNESS
    from bevbuild.world.ground import Ground
    from bevbuild.world.roads import build_layout
    from bevbuild.world.sequence import build_static_world

    for seed in (5, 102):
        layout = build_layout("highway", seed, 60.0, 120.0)
        mesh = build_static_world(layout, Ground(seed), seed)
        poles = np.unique(mesh.instance[mesh.label == POLE])
        signs = np.unique(mesh.instance[mesh.label == TRAFFIC_SIGN])
        length = sum(e.s1 - e.s0 for e in layout.edges if e.kind == "shoulder")
        assert len(poles) > length / 50  # at least the delineators, one per 50 m a side
        assert len(signs) > length / 100  # at least the marker signs
        spans = np.unique(mesh.instance[np.isin(mesh.label, [BRIDGE, TRAFFIC_SIGN])])
        assert len(spans) > len(signs) - length / 90  # gantry boards or overpasses too
        up, area = _up_facing(mesh, GUARD_RAIL)
        # the beams' tops (posts add a little): 2 rails a shoulder edge, 0.1 m thick
        top = area[up].sum()
        assert top > 0.95 * length * RUN_THICKNESS[GUARD_RAIL]
        if (mesh.label == WALL).any():
            up, area = _up_facing(mesh, WALL)
            assert area[up].sum() > 0
