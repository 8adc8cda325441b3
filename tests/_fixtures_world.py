"""Shared fixtures of the procedural world (generate-world), for any stage's tests."""

from __future__ import annotations

from pathlib import Path

import pytest

TOWN_LOG_SEQUENCE = "town-fixture"
TOWN_LOG_FRAMES = 300


@pytest.fixture(scope="session")
def town_log(tmp_path_factory) -> Path:
    """ONE generated town sequence, shared by the whole test session (about 10 s to build).

    Returns the sequence folder `WORKSPACE/logs/town-fixture/` of a fresh workspace
    (`Workspace(path.parent.parent)`): a bevbuild-log/1 log of 300 sweeps at 10 Hz (30 s,
    about 270 m of driving through turns, curves and straights at 8-12 m/s) of the
    procedural `town` with seed 1, seen by a 32 x 512 LiDAR (vertical FOV -24.9..2 deg,
    80 m range, 1.8 m mount, 1 cm range noise, motion compensated), about 16,000 points a
    sweep. Ground-truth sensor->world poses on every frame; CARLA labels with road, sidewalk,
    building, wall, fence, pole, traffic light, traffic sign, vegetation, terrain,
    pedestrian, car (parked and moving), truck, road marking; instance ids (static objects
    < 1,000,000 <= moving vehicles < 2,000,000 <= pedestrians). `meta.json["generator"]`
    regenerates it exactly. Read it, never modify it.
    """
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    root = tmp_path_factory.mktemp("town-log-ws")
    path = root / "logs" / TOWN_LOG_SEQUENCE
    spec = SequenceSpec(name=TOWN_LOG_SEQUENCE, scenario="town", seed=1, frames=TOWN_LOG_FRAMES)
    generate_sequence(spec, SensorConfig(channels=32, azimuth_steps=512), path)
    return path
