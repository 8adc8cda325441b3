"""What every importer yields: a sequence of frames in bevbuild's conventions, one at a time.

An importer is a class over one recorded sequence with `__len__` and `__getitem__(i) ->
SourceFrame`; it checks the layout when constructed (file lists, poses, times: small) and reads
the points of a frame only when asked, so an import streams and its memory does not grow with
the length of the sequence.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import BevbuildError


class SequenceFolder:
    """An importer's base: one recorded sequence folder, read one frame at a time.

    A subclass sets the class attributes below and, when constructed, checks the layout and
    sets `sensor` (the log's sensor description), `labelled`, `times` (seconds per frame) and
    any `warnings`; the import stage reads those, `len()`, `[i]` and `describe()` (provenance
    for the log's meta.json)."""

    format: str  # its name in the registry of formats (bevbuild/log_sources.py)
    taxonomy: str  # the taxonomy its label ids are in
    labels_folder = ""  # where its labels are, under the sequence folder (for messages)
    shipped_recipe: str | None = None  # pipelines/<this>.toml fits its labels

    def __init__(self, src: str | Path):
        self.src = Path(src)
        self.name = self.src.resolve().name
        self.warnings: list[str] = []

    @classmethod
    def tree(cls, src: Path, names: list[str] | None) -> list[tuple[str, Callable[[], Any]]]:
        """(name, opener) of each sequence under `src` (those in `names`, when given), in
        order; an opener constructs the reader. By default `src` is one sequence's folder."""
        name = src.resolve().name
        if names is not None and names != [name]:
            raise BevbuildError(f"{cls.format} reads one sequence's folder here: {name!r}", src)
        return [(name, lambda: cls(src))]

    def input_files(self) -> list[Path]:
        """Every file the import reads (their sizes and times tell a rerun what changed)."""
        return sorted(p for p in self.src.rglob("*") if p.is_file())


@dataclass
class SourceFrame:
    """One sweep, converted: sensor frame x forward, y left, z up (right-handed), metres."""

    frame: int
    timestamp: float  # seconds
    pose: np.ndarray | None  # (4, 4) float64 sensor -> world, right-handed
    xyz: np.ndarray  # (N, 3) float32
    t: np.ndarray  # (N,) float32 seconds within the sweep
    instance: np.ndarray  # (N,) uint32
    label: np.ndarray  # (N,) int64 label ids of the source (before the taxonomy check)
    label_file: Path  # where the labels came from, for messages


def sweep_time(xyz: np.ndarray, rate_hz: float) -> np.ndarray:
    """Time of each point within a sweep, from its azimuth.

    A spinning LiDAR (the HDL-64E of KITTI, CARLA's ray-cast LiDAR) turns clockwise seen from
    above; the sweep is taken to start and end behind the sensor (azimuth ±180°), passing the
    left side at a quarter, the front at half and the right side at three quarters of the
    sweep: t = ((π − atan2(y, x)) / 2π mod 1) / rate, in [0, 1 / rate). This is kiss-icp's
    KITTI-raw convention (`0.5 · (−atan2(y, x) / π + 1)` of the sweep).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    fraction = np.mod((np.pi - azimuth) / (2 * np.pi), 1.0)
    return (fraction / rate_hz).astype(np.float32)


_TRAILING_NUMBER = re.compile(r"(\d+)$")


def frame_number(path: Path) -> int:
    """The frame number a file name ends with (`000123.bin`, `lidar_123.ply`)."""
    match = _TRAILING_NUMBER.search(path.stem)
    if match is None:
        raise BevbuildError("file name does not end with a frame number", path)
    return int(match.group(1))


def numbered_files(folder: Path, suffixes: tuple[str, ...]) -> tuple[np.ndarray, list[Path]]:
    """The files of `folder` with one of `suffixes`, sorted by frame number; duplicates refused."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes and p.is_file())
    by_frame: dict[int, Path] = {}
    for path in files:
        n = frame_number(path)
        if n in by_frame:
            raise BevbuildError(f"frame {n} also comes from {by_frame[n].name}", path)
        by_frame[n] = path
    frames = np.array(sorted(by_frame), dtype=np.int64)
    return frames, [by_frame[int(n)] for n in frames]


def read_number_rows(path: Path, width: int, what: str) -> np.ndarray:
    """A text file of whitespace-separated numbers, `width` per line: (lines, width) float64.

    Blank lines at the end are allowed; any other bad line is an error naming the file and line.
    """
    if not path.is_file():
        raise BevbuildError(f"missing {what}", path)
    try:
        lines = path.read_text().rstrip().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BevbuildError(f"cannot read {what}: {exc}", path) from None
    rows = []
    for number, line in enumerate(lines, start=1):
        words = line.split()
        if len(words) != width:
            raise BevbuildError(
                f"line {number} has {len(words)} numbers, expected {width} ({what})", path
            )
        try:
            rows.append([float(w) for w in words])
        except ValueError:
            raise BevbuildError(
                f"line {number} is not numbers: {line.strip()[:60]!r}", path
            ) from None
    out = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    if not np.all(np.isfinite(out)):
        bad = int(np.argwhere(~np.isfinite(out))[0, 0]) + 1
        raise BevbuildError(f"line {bad} holds a non-finite number ({what})", path)
    return out


def check_finite(xyz: np.ndarray, path: Path) -> None:
    if not np.all(np.isfinite(xyz)):
        i = int(np.argwhere(~np.isfinite(xyz))[0, 0])
        raise BevbuildError(f"point {i} has a non-finite coordinate {xyz[i].tolist()}", path)
