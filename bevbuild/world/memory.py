"""What generate-world's jobs need in memory, estimated from the sensor and the frames before
anything is built, and the bounds of the sensor and the sequences.

A job holds one sweep's rays and what each becomes (the rays, hits, kept points and their
temporaries: about `RAY_BYTES` a ray) and the static world along the ego's route, which grows
with the sequence's frames (`FRAME_BYTES` a frame, the highway's the widest), over the
interpreter and the libraries (`BASE_BYTES`). Every job running at once holds its own. A
recipe that cannot fit is refused with one line naming the key and the numbers, like
accumulate's grid (`accumulate/inputs.py`, `check_fits`).
"""

from __future__ import annotations

from ..errors import BevbuildError
from ..memory import available_bytes, gigabytes

MAX_CHANNELS = 1024  # vertical beams (sensors have 16 to 128)
MAX_AZIMUTH_STEPS = 1 << 17  # horizontal samples a sweep (sensors have 512 to 4096)
MAX_FRAMES = 1_000_000  # sweeps a sequence (a day at 10 Hz)

BASE_BYTES = 1000 * 10**6
RAY_BYTES = 200
FRAME_BYTES = {"highway": 600 * 10**3}
OTHER_FRAME_BYTES = 100 * 10**3


def check_bounds(sensor, specs, source: str) -> None:
    """Each bound of the sensor and of the sequences' frames; one line naming the key."""
    for key, value, limit in (
        ("channels", sensor.channels, MAX_CHANNELS),
        ("azimuth_steps", sensor.azimuth_steps, MAX_AZIMUTH_STEPS),
    ):
        if value > limit:
            raise BevbuildError(f"key 'world.sensor.{key}': {value} is more than {limit}", source)
    for spec in specs:
        if spec.frames > MAX_FRAMES:
            raise BevbuildError(
                f"key 'world.sequences': sequence {spec.name!r} has {spec.frames} frames, more"
                f" than {MAX_FRAMES} (generate a long drive as several sequences)",
                source,
            )


def job_bytes(sensor, frames: int, scenario: str) -> int:
    """Peak bytes of one job generating a sequence of `frames` frames."""
    rays = sensor.channels * sensor.azimuth_steps
    return BASE_BYTES + RAY_BYTES * rays + FRAME_BYTES.get(scenario, OTHER_FRAME_BYTES) * frames


def check_fits(sensor, specs, workers: int, source: str, available: int | None = None) -> int:
    """The estimate for `workers` jobs at once, each as large as the largest; BevbuildError
    naming the sensor (or the frames, where they weigh more) when it exceeds the available
    memory."""
    if not specs:
        return 0
    largest = max(specs, key=lambda s: job_bytes(sensor, s.frames, s.scenario))
    jobs = max(1, workers)
    need = jobs * job_bytes(sensor, largest.frames, largest.scenario)
    have = available_bytes() if available is None else available
    if have is None or need <= have:
        return need
    rays = sensor.channels * sensor.azimuth_steps
    frame_bytes = FRAME_BYTES.get(largest.scenario, OTHER_FRAME_BYTES) * largest.frames
    if RAY_BYTES * rays >= frame_bytes:
        key, fix = "world.sensor.azimuth_steps", "fewer azimuth_steps or channels"
        what = f"{sensor.channels} x {sensor.azimuth_steps} rays a sweep"
    else:
        key, fix = "world.sequences", "fewer frames a sequence"
        what = f"sequence {largest.name!r} of {largest.frames} frames ({largest.scenario})"
    raise BevbuildError(
        f"key {key!r}: {what} need about {gigabytes(need)} for {jobs} job(s) at once, more"
        f" than the {gigabytes(have)} available ({fix}, or fewer workers)",
        source,
    )
