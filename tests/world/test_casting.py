"""Casting one sweep ahead in a second process (bevbuild/world/casting.py): the same hits as
casting in this process, the same log bytes, and a clear error when the process dies."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from bevbuild.errors import BevbuildError
from bevbuild.recipe import SensorConfig, SequenceSpec
from bevbuild.world import generate_sequence
from bevbuild.world.casting import CastAhead, InlineCaster
from bevbuild.world.lidar import Lidar, StaticScene
from bevbuild.world.sequence import build_world
from bevbuild.world.traffic import Traffic

SENSOR = SensorConfig(channels=16, azimuth_steps=256)


def _world(scenario="town", seed=3, frames=12):
    spec = SequenceSpec(name="c", scenario=scenario, seed=seed, frames=frames)
    layout, ground, mesh = build_world(spec, SENSOR)
    traffic = Traffic(layout, ground, seed, SENSOR.rate_hz, SENSOR.max_range_m)
    poses = []
    for _ in range(frames + 1):
        start, _end = traffic.step()
        poses.append(traffic.sensor_pose(start, SENSOR.mount_height_m))
    return mesh, poses


def test_cast_ahead_hits_equal_a_cast_in_this_process():
    mesh, poses = _world()
    lidar = Lidar(SENSOR)
    static = StaticScene(mesh)  # the reference: RaycastingScene.cast_rays here
    with CastAhead(mesh, lidar.n_rays) as ahead, InlineCaster(mesh, lidar.n_rays) as inline:
        # two sweeps in flight, as the generator keeps them
        for f in range(2):
            for c in (ahead, inline):
                lidar.rays(poses[f], poses[f + 1], out=c.rays_buffer(f))
                c.submit(f)
        for f in range(len(poses) - 1):
            t_ref, prim_ref = static.cast(lidar.rays(poses[f], poses[f + 1])[0])
            t_a, prim_a = ahead.result(f)
            t_i, prim_i = inline.result(f)
            np.testing.assert_array_equal(t_a, t_ref)
            np.testing.assert_array_equal(prim_a, prim_ref)
            np.testing.assert_array_equal(t_i, t_ref)
            np.testing.assert_array_equal(prim_i, prim_ref)
            assert np.isfinite(t_ref).mean() > 0.3  # the sweep sees the town
            nxt = f + 2
            if nxt < len(poses) - 1:
                for c in (ahead, inline):
                    lidar.rays(poses[nxt], poses[nxt + 1], out=c.rays_buffer(nxt))
                    c.submit(nxt)


def _digest(path: Path) -> dict[str, str]:
    return {
        name: hashlib.sha256((path / name).read_bytes()).hexdigest()
        for name in ("points.parquet", "frames.parquet")
    }


@pytest.mark.parametrize("scenario", ["town", "highway"])
def test_the_log_is_the_same_cast_ahead_or_not(tmp_path, scenario):
    spec = SequenceSpec(name="s", scenario=scenario, seed=2, frames=15)
    generate_sequence(spec, SENSOR, tmp_path / "ahead", cast_ahead=True)
    generate_sequence(spec, SENSOR, tmp_path / "inline", cast_ahead=False)
    assert _digest(tmp_path / "ahead") == _digest(tmp_path / "inline")


def test_the_shared_file_is_gone_once_the_child_has_it(tmp_path):
    mesh, _ = _world(frames=1)
    folder = Path("/dev/shm") if os.path.isdir("/dev/shm") else None
    before = set(folder.glob("bevbuild-cast-*")) if folder else set()
    with CastAhead(mesh, Lidar(SENSOR).n_rays):
        if folder:
            assert set(folder.glob("bevbuild-cast-*")) == before


def test_a_dead_casting_process_is_an_error_not_a_hang():
    mesh, poses = _world(frames=2)
    lidar = Lidar(SENSOR)
    with CastAhead(mesh, lidar.n_rays) as ahead:
        ahead._process.kill()
        ahead._process.wait()
        lidar.rays(poses[0], poses[1], out=ahead.rays_buffer(0))
        with pytest.raises(BevbuildError, match="ray-casting process failed"):  # one line
            ahead.submit(0)
            ahead.result(0)


def test_results_are_collected_in_order():
    mesh, poses = _world(frames=2)
    lidar = Lidar(SENSOR)
    with CastAhead(mesh, lidar.n_rays) as ahead:
        for f in range(2):
            lidar.rays(poses[f], poses[f + 1], out=ahead.rays_buffer(f))
            ahead.submit(f)
        with pytest.raises(RuntimeError, match="two sweeps"):
            ahead.rays_buffer(2)
        with pytest.raises(RuntimeError, match="not the next"):
            ahead.result(1)
        ahead.result(0)
        ahead.result(1)
