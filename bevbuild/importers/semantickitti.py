"""SemanticKITTI layout: one sequence folder `sequences/NN/` of the KITTI odometry benchmark.

    velodyne/000000.bin   float32 x, y, z, remission per point (16 bytes), velodyne frame
    labels/000000.label   uint32 per point: lower 16 bits semantic id, upper 16 instance id
    poses.txt             3x4 row-major per line: camera-0 pose of frame i in camera-0 of frame 0
    calib.txt             `Tr:` 12 numbers, velodyne -> camera 0 (3x4 row-major)
    times.txt             seconds of each frame

The LiDAR pose of frame i is Tr⁻¹ · P_i · Tr (velodyne i -> velodyne 0, so the world is the
velodyne frame of frame 0). The velodyne frame is already x forward, y left, z up. Remission is
not part of bevbuild-log/1 and is dropped. Without `labels/` (the test split) every point is
`unlabeled` and the sequence serves odometry only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from ..log_checks import pose_faults
from .source import (
    SequenceFolder,
    SourceFrame,
    check_finite,
    numbered_files,
    read_number_rows,
    sweep_time,
)

# The Velodyne HDL-64E S2 of the KITTI car (Geiger et al., IJRR 2013): 64 beams from +2° to
# -24.9°, 120 m range, 10 Hz, mounted 1.73 m above the road. KITTI odometry scans are already
# motion-compensated, so the per-point `t` derived from the azimuth is nominal: don't deskew.
KITTI_SENSOR = {
    "model": "Velodyne HDL-64E (KITTI)",
    "channels": 64,
    "vertical_fov_deg": [-24.9, 2.0],
    "azimuth_steps": 2000,  # about 0.18° at 10 Hz, as KITTI's ~120k points per scan imply
    "max_range_m": 120.0,
    "mount_height_m": 1.73,
    "rate_hz": 10.0,
    "motion_compensated": True,
    "point_time": "azimuth",
}


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 velodyne -> camera-0 transform `Tr` of a KITTI calib.txt."""
    if not path.is_file():
        raise BevbuildError("missing calib.txt (needs the `Tr:` velodyne -> camera line)", path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BevbuildError(f"cannot read calib.txt: {exc}", path) from None
    for number, line in enumerate(lines, start=1):
        key, _, values = line.partition(":")
        if key.strip() != "Tr":
            continue
        try:
            numbers = [float(v) for v in values.split()]
        except ValueError:
            raise BevbuildError(f"line {number}: `Tr:` values are not numbers", path) from None
        if len(numbers) != 12 or not np.all(np.isfinite(numbers)):
            raise BevbuildError(f"line {number}: `Tr:` needs 12 finite numbers", path)
        tr = np.eye(4)
        tr[:3, :4] = np.reshape(numbers, (3, 4))
        if abs(np.linalg.det(tr[:3, :3])) < 1e-6:
            raise BevbuildError(f"line {number}: `Tr:` is not invertible", path)
        return tr
    raise BevbuildError("no `Tr:` line (velodyne -> camera 0)", path)


def camera_to_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """(N, 3, 4) or (N, 4, 4) camera-0 poses -> (N, 4, 4) LiDAR poses Tr⁻¹ · P_i · Tr."""
    n = len(camera_poses)
    p = np.zeros((n, 4, 4))
    p[:, :3, :4] = np.asarray(camera_poses, dtype=np.float64).reshape(n, -1, 4)[:, :3, :4]
    p[:, 3, 3] = 1.0
    return np.linalg.inv(tr) @ p @ tr


class SemanticKittiSequence(SequenceFolder):
    """Frames of one SemanticKITTI sequence folder, read one scan at a time."""

    format = "semantickitti"
    taxonomy = "semantickitti"
    labels_folder = "labels"
    shipped_recipe = "semantickitti"

    @classmethod
    def tree(cls, src: Path, names: list[str] | None):
        """One sequence folder (`…/sequences/08`), or a tree: the SemanticKITTI root, its
        `dataset/` or its `sequences/` folder; every `NN/` there with a `velodyne/` folder."""
        if (src / "velodyne").is_dir():
            return super().tree(src, names)
        for base in (src / "sequences", src / "dataset" / "sequences", src):
            folders = sorted(d for d in base.glob("*") if (d / "velodyne").is_dir())
            if folders:
                break
        else:
            raise BevbuildError(
                "no velodyne/ folder: not a SemanticKITTI sequence folder (sequences/NN) nor a "
                "tree of them (sequences/NN/velodyne)",
                src / "velodyne",
            )
        by_name = {d.name: d for d in folders}
        if names is not None:
            unknown = [n for n in names if n not in by_name]
            if unknown:
                raise BevbuildError(
                    f"no sequence {unknown[0]!r} here (found {', '.join(by_name)})", base
                )
            by_name = {n: by_name[n] for n in sorted(set(names))}
        return [(name, lambda d=d: cls(d)) for name, d in by_name.items()]

    def __init__(self, src: str | Path):
        super().__init__(src)
        self.sensor = dict(KITTI_SENSOR)
        velodyne = self.src / "velodyne"
        if not velodyne.is_dir():
            raise BevbuildError(
                "no velodyne/ folder: not a SemanticKITTI sequence folder (sequences/NN)", velodyne
            )
        self.frames, self.scans = numbered_files(velodyne, (".bin",))
        if not self.scans:
            raise BevbuildError("no .bin scans", velodyne)

        self.label_files = self._label_files()
        self.labelled = self.label_files is not None
        if not self.labelled:
            self.warnings.append(
                f"{self.src / 'labels'}: no labels (test split?): every point is imported as "
                "unlabeled; the sequence serves odometry only"
            )

        tr = read_calib_tr(self.src / "calib.txt")
        poses_path = self.src / "poses.txt"
        camera_poses = read_number_rows(poses_path, 12, "poses.txt, one 3x4 camera-0 pose per line")
        times = read_number_rows(self.src / "times.txt", 1, "times.txt, seconds per frame")[:, 0]
        last = int(self.frames[-1])
        times_path = self.src / "times.txt"
        for path, count, what in (
            (poses_path, len(camera_poses), "poses"),
            (times_path, len(times), "times"),
        ):
            if count <= last:
                raise BevbuildError(
                    f"short file: {count} {what}, but scan {self.scans[-1].name} is frame {last}",
                    path,
                )
        if len(camera_poses) != len(self.scans):
            self.warnings.append(
                f"{poses_path}: {len(camera_poses)} poses for {len(self.scans)} scans; only the "
                "frames with a scan are imported"
            )
        rows = np.zeros((len(camera_poses), 4, 4))
        rows[:, :3] = camera_poses.reshape(-1, 3, 4)
        rows[:, 3, 3] = 1.0
        for line, what in pose_faults(rows)[:1]:
            raise BevbuildError(f"line {line + 1}: {what} (a rigid 3x4 camera pose)", poses_path)
        self.tr = tr
        self.poses = camera_to_lidar_poses(camera_poses[self.frames], tr)
        self.times = times[self.frames]

    def _label_files(self) -> list[Path] | None:
        folder = self.src / "labels"
        if not folder.is_dir():
            return None
        frames, files = numbered_files(folder, (".label",))
        if not files:
            return None
        scans = dict(zip(self.frames.tolist(), self.scans, strict=True))
        labels = dict(zip(frames.tolist(), files, strict=True))
        for n, scan in scans.items():
            if n not in labels:
                raise BevbuildError(
                    f"mismatched frame numbering: no label file for scan {scan.name} (frame {n})",
                    folder / f"{scan.stem}.label",
                )
        for n, label in labels.items():
            if n not in scans:
                raise BevbuildError(
                    f"mismatched frame numbering: no scan velodyne/{label.stem}.bin for this "
                    f"label file (frame {n})",
                    label,
                )
        return [labels[n] for n in scans]

    def __len__(self) -> int:
        return len(self.scans)

    def describe(self) -> dict:
        return {"labelled": self.labelled, "Tr": self.tr[:3].reshape(-1).tolist()}

    def input_files(self) -> list[Path]:
        texts = [self.src / name for name in ("calib.txt", "poses.txt", "times.txt")]
        return texts + self.scans + (self.label_files or [])

    def __getitem__(self, i: int) -> SourceFrame:
        scan = self.scans[i]
        size = scan.stat().st_size
        if size % 16:
            raise BevbuildError(
                f"size {size} bytes is not a multiple of 16 (float32 x, y, z, remission)", scan
            )
        points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
        xyz = np.ascontiguousarray(points[:, :3])
        check_finite(xyz, scan)
        n = len(xyz)
        if self.label_files is None:
            label_file = self.src / "labels"
            semantic = np.zeros(n, dtype=np.int64)
            instance = np.zeros(n, dtype=np.uint32)
        else:
            label_file = self.label_files[i]
            size = label_file.stat().st_size
            if size % 4 or size // 4 != n:
                raise BevbuildError(
                    f"{size / 4:g} labels (uint32) for the {n} points of {scan.name}", label_file
                )
            raw = np.fromfile(label_file, dtype="<u4")
            semantic = (raw & 0xFFFF).astype(np.int64)
            instance = (raw >> 16).astype(np.uint32)
        return SourceFrame(
            frame=int(self.frames[i]),
            timestamp=float(self.times[i]),
            pose=self.poses[i],
            xyz=xyz,
            t=sweep_time(xyz, self.sensor["rate_hz"]),
            instance=instance,
            label=semantic,
            label_file=label_file,
        )
