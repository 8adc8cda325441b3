"""generate-world refuses what cannot fit before anything is built (docs/reliability.md,
"Recipes"): a sensor or sequences beyond their bounds, and an estimate from the sensor and
the frames over the available memory, one line naming the key with the numbers.

Each case runs the CLI in a process whose address space is capped, with a timeout: before
these checks the same recipes grew until the kernel killed them."""

from __future__ import annotations

import subprocess
import sys

import pytest
import tomli_w

from bevbuild.world.memory import check_fits, job_bytes


def _recipe(tmp_path, sensor=None, frames=50, scenario="town", workers=1):
    data = {
        "name": "world-bounds",
        "splits": {"train": ["w-a"]},
        "world": {
            "sensor": {"channels": 16, "azimuth_steps": 256, **(sensor or {})},
            "sequences": [{"name": "w-a", "scenario": scenario, "seed": 1, "frames": frames}],
            "workers": workers,
        },
    }
    path = tmp_path / "recipe.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _generate_capped(tmp_path, recipe) -> str:
    """generate-world in a process of at most 4 GB of address space: its stderr, checked to
    be one line and exit 2 with nothing written under the workspace."""
    cap = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30));"
        " from bevbuild.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    ws = tmp_path / "ws"
    done = subprocess.run(
        [sys.executable, "-c", cap, "-w", str(ws), "-p", str(recipe), "generate-world", "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (ws / "logs").exists() or not any((ws / "logs").iterdir())
    return done.stderr


@pytest.mark.parametrize(
    "sensor, frames, message",
    [
        ({"azimuth_steps": 100_000_000}, 50, "'world.sensor.azimuth_steps': 100000000 is more"),
        ({"channels": 100_000}, 50, "key 'world.sensor.channels': 100000 is more than 1024"),
        ({}, 10**9, "sequence 'w-a' has 1000000000 frames, more than 1000000"),
    ],
)
def test_a_sensor_or_sequence_beyond_its_bounds_is_refused(tmp_path, sensor, frames, message):
    err = _generate_capped(tmp_path, _recipe(tmp_path, sensor, frames))
    assert message in err and str(tmp_path / "recipe.toml") in err


def test_what_cannot_fit_in_memory_is_refused_with_the_numbers(tmp_path):
    """1024 x 131072 rays a sweep (within the bounds) on 64 workers: about 1.8 TB."""
    sensor = {"channels": 1024, "azimuth_steps": 1 << 17}
    err = _generate_capped(tmp_path, _recipe(tmp_path, sensor, workers=64))
    assert "key 'world.sensor.azimuth_steps': 1024 x 131072 rays a sweep need about" in err
    assert "GB for 64 job(s) at once, more than the" in err and "GB available" in err


def test_a_long_highway_is_refused_naming_its_frames(tmp_path):
    err = _generate_capped(tmp_path, _recipe(tmp_path, frames=10**6, scenario="highway",
                                             workers=8))  # fmt: skip
    assert "key 'world.sequences': sequence 'w-a' of 1000000 frames (highway) need about" in err


def test_the_estimate_is_above_what_a_sequence_takes(tmp_path):
    """A sequence of a million rays a sweep, generated in a process of its own: its peak
    resident memory is below the estimate."""
    from bevbuild.recipe import SensorConfig

    code = (
        "import sys; from pathlib import Path;"
        " from bevbuild.recipe import SensorConfig, SequenceSpec;"
        " from bevbuild.world import generate_sequence;"
        " generate_sequence(SequenceSpec(name='m', scenario='town', seed=1, frames=3),"
        " SensorConfig(channels=64, azimuth_steps=16384), Path(sys.argv[1]), cast_ahead=False);"
        # VmHWM is this process's own peak: ru_maxrss also counts the forking parent's
        # (Linux carries the old memory's high-water mark across exec), here pytest's.
        " hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0];"
        " print(int(hwm.split()[1]) * 1024)"
    )
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "m")], capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    peak = int(done.stdout.split()[-1])
    estimate = job_bytes(SensorConfig(channels=64, azimuth_steps=16384), 3, "town")
    assert peak < estimate, (peak, estimate)
    assert check_fits(SensorConfig(), [], 4, "r.toml", available=10**9) == 0
