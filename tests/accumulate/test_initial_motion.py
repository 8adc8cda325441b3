"""KISS-ICP's first motion from a small search (`accumulate.odometry.first_motion`): a highway
ego already at speed at the first sweep, which locked onto standing still from a zero guess,
tracks; against the log's ground-truth poses."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.accumulate import acc_kiss_odometry

from bevbuild.accumulate.odometry import KissOdometry, first_motion_guesses


def test_guesses_are_none_then_horizontal_steps_nearest_first():
    guesses = first_motion_guesses(max_step=3.0, step=1.0, directions=8)
    assert len(guesses) == 1 + 3 * 8
    np.testing.assert_array_equal(guesses[0], np.eye(4))
    lengths = np.linalg.norm(guesses[:, :3, 3], axis=1)
    assert np.all(np.diff(lengths) > -1e-9) and lengths[-1] == pytest.approx(3.0)
    np.testing.assert_array_equal(guesses[:, :3, :3], np.tile(np.eye(3), (len(guesses), 1, 1)))
    assert np.all(guesses[:, 2, 3] == 0)  # horizontal


@pytest.fixture(scope="module")
def fast_highway(tmp_path_factory):
    """40 sweeps of the procedural highway, seed 2 (32 x 512): the ego drives 2.5 m a sweep
    from the first one, between guard-rail posts every 2 m (about 10 s to build)."""
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    path = tmp_path_factory.mktemp("highway") / "highway-002"
    spec = SequenceSpec(name="highway-002", scenario="highway", seed=2, frames=40)
    generate_sequence(spec, SensorConfig(channels=32, azimuth_steps=512), path)
    return path


def test_a_highway_start_at_speed_tracks(fast_highway, monkeypatch):
    found = acc_kiss_odometry(fast_highway, "highway")
    gt, est = found["gt"], found["estimate"]
    travel = np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3])
    assert travel > 80.0  # at speed from the start
    assert found["errors"]["rel_translation_pct"] < 2.0, found["errors"]
    assert np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) < 0.02 * travel

    # from KISS-ICP's own first guess (no motion) the same log locks onto standing still
    monkeypatch.setattr(KissOdometry, "SEARCH_FIRST_MOTION", False)
    locked = acc_kiss_odometry(fast_highway, "highway")
    assert locked["errors"]["rel_translation_pct"] > 50.0, locked["errors"]
    assert np.linalg.norm(locked["estimate"][-1, :3, 3] - gt[0, :3, 3]) < 0.2 * travel


def test_the_search_gives_the_same_poses_on_every_run(fast_highway):
    first, again = (
        acc_kiss_odometry(fast_highway, "highway")["estimate"],
        acc_kiss_odometry(fast_highway, "highway")["estimate"],
    )
    np.testing.assert_array_equal(first, again)
