"""Fixtures of the accumulate/dataset/odometry tests: small hand-made street scenes ray-cast
with Open3D's `RaycastingScene` and written as `bevbuild-log/1` logs with `LogWriter`, so these
tests never depend on the world generator.

A scene is flat ground (z = 0) along a path of straight and curved pieces: road within 4 m of
the centre line, a road marking on it, sidewalk to 7 m, terrain beyond; boxes for buildings
set back from the path, poles, canopies, parked cars (a dynamic class) and tree crowns above
2 m. The
sensor rides at `mount` metres over the path, x forward, y left, z up; each sweep is cast
from the frame's pose (no motion within a sweep); `t` is the azimuth's time in the sweep.

- `acc_make_log(path, ...)` writes one log and returns its ground-truth poses.
- `acc_workspace(tmp_path_factory)` (session): a workspace with three logs and a recipe;
  `acc_recipe_dict()` is that recipe as a dict for variations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ACC_ROAD, ACC_SIDEWALK, ACC_BUILDING, ACC_POLE, ACC_VEG = 1, 2, 3, 6, 9
ACC_TERRAIN, ACC_CAR, ACC_STATIC, ACC_MARKING = 10, 14, 20, 24


def acc_path(length_m: float, kind: str = "curvy", step: float = 0.1) -> np.ndarray:
    """(n, 3) x, y, heading of a path sampled every `step` metres."""
    n = int(np.ceil(length_m / step)) + 1
    s = np.arange(n) / (1.0 / step)  # i / 10 is exact where i * 0.1 is not
    if kind == "straight":  # exact coordinates: x = s
        return np.stack([s, np.zeros(n), np.zeros(n)], axis=1)
    # Straight, left curve, straight, right curve, ...: curvature as a function of s.
    kappa = np.where((s % 60) < 25, 0.0, np.where((s // 60) % 2 == 0, 1 / 30, -1 / 40))
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * step)])
    x = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * step)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * step)])
    return np.stack([x, y, heading], axis=1)


def _box(center, size, yaw):
    """Vertices (8, 3) and triangles (12, 3) of a box standing at `center` (x, y, z_bottom)."""
    sx, sy, sz = size
    corners = np.array(
        [[dx * sx / 2, dy * sy / 2, dz * sz] for dz in (0, 1) for dy in (-1, 1) for dx in (-1, 1)]
    )
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    verts = corners @ rot.T + np.asarray(center)
    tris = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]
    )  # fmt: skip
    return verts, tris


def acc_scene_objects(path: np.ndarray, seed: int, cars: bool = True):
    """[(label, vertices, triangles)] of buildings, poles, cars and trees along `path`."""
    rng = np.random.default_rng(seed)
    objects = []
    length = len(path) * 0.1
    s = -20.0
    while s < length + 20:
        i = int(np.clip(s / 0.1, 0, len(path) - 1))
        x, y, h = path[i]
        if s < 0 or s > length:  # extend straight beyond the ends
            d = s if s < 0 else s - length
            x, y = x + d * np.cos(h), y + d * np.sin(h)
        nx, ny = -np.sin(h), np.cos(h)
        for side in (-1, 1):
            if rng.random() < 0.8:
                off = side * rng.uniform(11, 15)
                size = (rng.uniform(5, 10), rng.uniform(4, 7), rng.uniform(4, 14))
                c = (x + nx * off, y + ny * off, 0.0)
                objects.append((ACC_BUILDING, *_box(c, size, h + rng.uniform(-0.2, 0.2))))
            if rng.random() < 0.5:
                off = side * 7.5
                c = (x + nx * off, y + ny * off, 0.0)
                objects.append((ACC_POLE, *_box(c, (0.3, 0.3, 5.0), h)))
            if rng.random() < 0.4:
                off = side * rng.uniform(8, 9.5)
                c = (x + nx * off, y + ny * off, 2.8)
                objects.append((ACC_VEG, *_box(c, (3.0, 3.0, 2.5), h)))
            if rng.random() < 0.4:  # canopies: horizontal surfaces that pin height
                off = side * rng.uniform(5, 7)
                c = (x + nx * off, y + ny * off, rng.uniform(2.8, 3.6))
                objects.append((ACC_STATIC, *_box(c, (4.0, 3.0, 0.2), h)))
            if cars and rng.random() < 0.3:
                off = side * 2.6
                c = (x + nx * off, y + ny * off, 0.0)
                objects.append((ACC_CAR, *_box(c, (4.5, 1.8, 1.5), h)))
        s += rng.uniform(9, 13)
    return objects


def acc_sensor(channels: int = 16, azimuth: int = 512, max_range: float = 60.0) -> dict:
    return {
        "channels": channels,
        "vertical_fov_deg": [-25.0, 3.0],
        "azimuth_steps": azimuth,
        "max_range_m": max_range,
        "mount_height_m": 1.8,
        "range_noise_m": 0.0,
        "dropout": 0.0,
        "rate_hz": 10.0,
    }


def acc_make_log(
    path: str | Path,
    *,
    sequence: str = "scene",
    frames: int = 60,
    step_m: float = 1.0,
    kind: str = "curvy",
    seed: int = 0,
    channels: int = 16,
    azimuth: int = 512,
    max_range: float = 60.0,
    noise: float = 0.0,
    with_poses: bool = True,
    embedding_table: np.ndarray | None = None,
    cars: bool = True,
    start_m: float = 0.0,
    raw: bool = False,
) -> np.ndarray:
    """Ray-cast a scene and write it as a log at `path`; returns the (frames, 4, 4) gt poses.

    With `embedding_table` (C, D) the log is open-vocabulary: each point carries the float16
    h* of its label instead of the label. With `raw` the sensor moves during the sweep (the
    next frame's pose is reached at the next sweep) and each point is in the sensor frame of
    its own firing time (`sensor.motion_compensated = false`), like the world generator's raw
    sweeps; else every sweep is cast from its frame's pose.
    """
    from scipy.spatial import cKDTree

    from bevbuild.logs import LogWriter
    from bevbuild.open3d_loader import open3d

    o3d = open3d()
    sensor = acc_sensor(channels, azimuth, max_range)
    if raw:
        sensor["motion_compensated"] = False
    mount = sensor["mount_height_m"]
    total = start_m + frames * step_m + 10
    path_xyh = acc_path(total + 20, kind)
    scene = o3d.t.geometry.RaycastingScene()
    labels_of = {}
    g = 400.0
    ground_v = np.array([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]], np.float32)
    ground_id = scene.add_triangles(
        o3d.core.Tensor(ground_v), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    )
    for label, verts, tris in acc_scene_objects(path_xyh, seed, cars):
        gid = scene.add_triangles(
            o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32))
        )
        labels_of[gid] = label
    tree = cKDTree(path_xyh[:, :2])

    lo, hi = np.radians(sensor["vertical_fov_deg"])
    elev = np.linspace(lo, hi, channels)
    # clockwise sweep, half a step off the axes (no point exactly on a cell edge of an axis-
    # aligned grid, which float rounding would put on either side)
    az = -(np.arange(azimuth) + 0.5) / azimuth * 2 * np.pi
    el, a = np.meshgrid(elev, az, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)], -1).reshape(-1, 3)
    t_ray = np.tile(np.arange(azimuth) / azimuth / sensor["rate_hz"], channels).astype(np.float32)
    rng = np.random.default_rng(seed + 1)
    lut = np.zeros(max(labels_of, default=ground_id) + 1, np.int64)
    for k, v in labels_of.items():
        lut[k] = v

    poses = np.zeros((frames, 4, 4))
    meta_kw = {}
    if embedding_table is not None:
        meta_kw = {"embedding_dim": int(embedding_table.shape[1]), "embedding_model": "test"}
    with LogWriter(
        path,
        sequence=sequence,
        source="procedural",
        taxonomy="carla",
        sensor=sensor,
        seed=seed,
        generator={"fixture": "acc_make_log", "kind": kind},
        **meta_kw,
    ) as writer:
        arc = np.arange(len(path_xyh)) / 10.0

        def along(s_m):  # x, y, heading at arc lengths s_m, interpolated
            return [np.interp(s_m, arc, path_xyh[:, k]) for k in range(3)]

        for f in range(frames):
            x, y, h = (float(v) for v in along(start_m + f * step_m))
            c, s = np.cos(h), np.sin(h)
            pose = np.eye(4)
            pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
            pose[:3, 3] = [x, y, mount]
            poses[f] = pose
            if raw:  # each ray from the pose at its firing time
                rx, ry, rh = along(start_m + (f + t_ray * sensor["rate_hz"]) * step_m)
                cr, sr = np.cos(rh), np.sin(rh)
                d_world = np.stack(
                    [
                        cr * dirs[:, 0] - sr * dirs[:, 1],
                        sr * dirs[:, 0] + cr * dirs[:, 1],
                        dirs[:, 2],
                    ],
                    1,
                )
                origin = np.stack([rx, ry, np.full_like(rx, mount)], 1)
            else:
                d_world = dirs @ pose[:3, :3].T
                origin = np.broadcast_to(pose[:3, 3], d_world.shape)
            rays = np.concatenate([origin, d_world], 1)
            hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
            rng_m = hit["t_hit"].numpy().astype(np.float64)
            gid = hit["geometry_ids"].numpy().astype(np.int64)
            ok = np.isfinite(rng_m) & (rng_m <= max_range)
            rng_m = rng_m[ok] + (rng.normal(0, noise, ok.sum()) if noise else 0.0)
            gid = gid[ok]
            xyz = dirs[ok] * rng_m[:, None]  # in the sensor frame at each ray's firing time
            world = origin[ok] + d_world[ok] * rng_m[:, None]
            label = lut[gid].astype(np.uint16)
            on_ground = gid == ground_id
            dist, _ = tree.query(world[on_ground, :2])
            lg = np.where(dist < 0.15, ACC_MARKING, np.where(dist < 4, ACC_ROAD, ACC_SIDEWALK))
            lg = np.where(dist >= 7, ACC_TERRAIN, lg)
            label[on_ground] = lg
            kw = {"label": label}
            if embedding_table is not None:
                kw = {"embedding": embedding_table[label].astype(np.float16)}
            writer.write_frame(
                f,
                f / sensor["rate_hz"],
                pose if with_poses else None,
                xyz.astype(np.float32),
                t_ray[ok],
                np.zeros(len(xyz), np.uint32),
                **kw,
            )
    return poses


def acc_recipe_dict(**accumulate) -> dict:
    """The recipe of `acc_workspace`: grid 32 at 1 m, horizons 8 m / 12 m, spacing 4 m."""
    acc = {
        "poses": "gt",
        "grid_size": 32,
        "resolution_m": 1.0,
        "past_horizon_m": 8.0,
        "future_horizon_m": 12.0,
        "spacing_m": 4.0,
        "workers": 1,
        "augment": {"copies": 2},
    }
    acc.update(accumulate)
    return {
        "name": "acc-test",
        "seed": 3,
        "taxonomy": "carla",
        "splits": {"train": ["acc-a", "acc-b"], "eval": ["acc-c"]},
        "accumulate": acc,
    }


@pytest.fixture(scope="session")
def acc_workspace(tmp_path_factory):
    """(workspace root, recipe dict): three 40-frame logs acc-a, acc-b (train), acc-c (eval)."""
    root = tmp_path_factory.mktemp("acc-ws")
    for k, name in enumerate(["acc-a", "acc-b", "acc-c"]):
        acc_make_log(root / "logs" / name, sequence=name, frames=40, seed=10 + k, step_m=0.8)
    return root, acc_recipe_dict()


def acc_line_poses(frames: int, start=(10.0, 5.0), heading_deg: float = 30.0, step: float = 1.0):
    """(frames, 4, 4) sensor poses along a straight line, sensor 1.8 m above z = 0."""
    h = np.radians(heading_deg)
    c, s = np.cos(h), np.sin(h)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    poses[:, 0, 3] = start[0] + c * step * np.arange(frames)
    poses[:, 1, 3] = start[1] + s * step * np.arange(frames)
    poses[:, 2, 3] = 1.8
    return poses


def acc_points_log(path, poses: np.ndarray, world: np.ndarray, labels: np.ndarray, name: str):
    """A log in which every frame sees the same world points (N, 3) with `labels`."""
    from bevbuild.logs import LogWriter

    with LogWriter(
        path, sequence=name, source="procedural", taxonomy="carla", sensor=acc_sensor()
    ) as w:
        for f, pose in enumerate(poses):
            local = (world - pose[:3, 3]) @ pose[:3, :3]  # world -> sensor frame
            n = len(local)
            w.write_frame(
                f, f * 0.1, pose, local, np.zeros(n), np.zeros(n, np.uint32), label=labels
            )


def acc_write_recipe(path, data: dict):
    import tomli_w

    path = Path(path)
    path.write_text(tomli_w.dumps(data))
    return path
