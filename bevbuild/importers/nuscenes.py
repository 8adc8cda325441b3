"""nuScenes with lidarseg labels, read from the release's own files (no nuscenes-devkit).

    DATAROOT/v1.0-trainval/   the database: JSON tables (arrays of objects) scene, sample,
                              sample_data, ego_pose, calibrated_sensor, category (with the
                              lidarseg `index` of each class) and lidarseg
    DATAROOT/samples/LIDAR_TOP/*.pcd.bin   key-frame sweeps: float32 x, y, z, intensity, ring
    DATAROOT/sweeps/LIDAR_TOP/*.pcd.bin    the sweeps between key frames (not imported)
    DATAROOT/lidarseg/v1.0-trainval/<token>_lidarseg.bin   uint8 category index per point

One log per scene, of its labelled key frames: the LIDAR_TOP sample_data rows that a lidarseg
row labels, in time order; `frame` is the key frame's position among the scene's samples. The
big tables (sample_data and ego_pose: a row per sweep of every sensor) are streamed once per
import and only the rows of the labelled key frames of the chosen scenes are kept.

Coordinates. nuScenes stores poses as a translation and a unit quaternion (w, x, y, z):
`ego_pose` (ego -> global) and `calibrated_sensor` (LIDAR_TOP -> ego; LIDAR_TOP's own x axis
points right, y forward). A world point is ego · calibrated_sensor · p. The log's sensor frame
is LIDAR_TOP's origin with the ego's axes (x forward, y left, z up), as every bevbuild log's
is: a point becomes R_cs · p and the pose ego · [I | t_cs], the same world point. The log's
world is nuScenes' global frame shifted so that the scene's first key frame's sensor is at the
origin (`meta.json` `import.world_origin`); the ego frame stands on the ground, so the sensor's
mount height is t_cs's z.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from .json_tables import table_rows
from .source import SequenceFolder, SourceFrame, check_finite, sweep_time

TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "lidarseg", "category")
POINT_BYTES = 20  # float32 x, y, z, intensity, ring index

# The Velodyne HDL-32E on the roof of nuScenes' cars (nuScenes data collection: 32 beams,
# 20 Hz, about 1,080 points a ring, up to 70 m, +10° to -30° vertical). The nuScenes paper
# reports its sweeps as ego-motion compensated, so `t` from the azimuth is nominal.
NUSCENES_SENSOR = {
    "model": "Velodyne HDL-32E (nuScenes LIDAR_TOP)",
    "channels": 32,
    "vertical_fov_deg": [-30.67, 10.67],
    "azimuth_steps": 1080,
    "max_range_m": 70.0,
    "rate_hz": 20.0,
    "motion_compensated": True,
    "point_time": "azimuth",
}


def quaternion_matrix(wxyz, where: Path, what: str) -> np.ndarray:
    """The 3x3 rotation of a nuScenes quaternion [w, x, y, z] (scalar first); not unit: error."""
    q = np.asarray(wxyz, dtype=np.float64)
    norm = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(q).all() or abs(norm - 1.0) > 1e-3:
        raise BevbuildError(
            f"{what}: rotation {list(wxyz)} is not a unit quaternion (w, x, y, z)", where
        )
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid(rotation, translation, where: Path, what: str) -> np.ndarray:
    """4x4 of a nuScenes `rotation` (w, x, y, z) and `translation` (x, y, z)."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise BevbuildError(f"{what}: translation {translation!r} is not 3 finite numbers", where)
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation, where, what)
    m[:3, 3] = t
    return m


def _field(row: dict, key: str, path: Path, number: int):
    try:
        return row[key]
    except KeyError:
        raise BevbuildError(f"row {number} has no {key!r}", path) from None


def _rows(path: Path, keys: tuple[str, ...]):
    """(row number, values of `keys`) of every row of a table."""
    for number, row in enumerate(table_rows(path)):
        yield number, tuple(_field(row, k, path, number) for k in keys)


def find_tables(src: Path) -> tuple[Path, Path]:
    """(dataroot, tables folder) of SRC: the dataroot holding one v1.0-*/ tables folder (the
    one with lidarseg.json when there are several), or a tables folder itself."""
    if (src / "scene.json").is_file():
        return src.parent, src
    found = sorted(d for d in src.iterdir() if d.is_dir() and (d / "scene.json").is_file())
    labelled = [d for d in found if (d / "lidarseg.json").is_file()]
    if not found:
        raise BevbuildError("no nuScenes tables here (a v1.0-*/ folder with scene.json)", src)
    if len(labelled) > 1 or (not labelled and len(found) > 1):
        names = ", ".join(d.name for d in (labelled or found))
        raise BevbuildError(f"several table versions ({names}): give SRC/<version>", src)
    return src, (labelled or found)[0]


@dataclass(frozen=True)
class KeyFrame:
    """One labelled LIDAR_TOP key frame, as the tables describe it."""

    sample: str
    timestamp_us: int
    ego_pose: str
    calibrated_sensor: str
    points: str  # file name under the dataroot
    labels: str  # file name under the dataroot


class NuScenesRelease:
    """The tables of a nuScenes release with lidarseg, reduced to the labelled key frames of
    the chosen scenes (streamed: no table is held whole)."""

    def __init__(self, src: str | Path, names: list[str] | None, categories: dict[int, str]):
        self.dataroot, self.tables = find_tables(Path(src))
        self.version = self.tables.name
        self._check_categories(categories)
        self.scenes = self._scenes(names)  # name -> token, sorted by name
        wanted = set(self.scenes.values())
        self.samples = self._samples(wanted)  # scene token -> [(timestamp, sample token)]
        self.key_frames = self._key_frames()  # sample token -> KeyFrame
        self.poses = self._poses()  # ego_pose / calibrated_sensor token -> 4x4

    def table(self, name: str) -> Path:
        return self.tables / f"{name}.json"

    def _check_categories(self, expected: dict[int, str]) -> None:
        path = self.table("category")
        for number, row in enumerate(table_rows(path)):
            name, index = _field(row, "name", path, number), row.get("index")
            if index is None:
                raise BevbuildError(
                    f"row {number} ({name!r}) has no lidarseg 'index': the category table of "
                    "nuScenes without nuScenes-lidarseg?",
                    path,
                )
            if not isinstance(index, int) or expected.get(index) != name:
                want = expected.get(index) if isinstance(index, int) else None
                raise BevbuildError(
                    f"row {number}: category {name!r} has lidarseg index {index!r}"
                    + (f", which the nuscenes taxonomy gives {want!r}" if want else "")
                    + " (not a nuScenes-lidarseg category table?)",
                    path,
                )

    def _scenes(self, names: list[str] | None) -> dict[str, str]:
        path = self.table("scene")
        scenes = {str(name): str(token) for _, (name, token) in _rows(path, ("name", "token"))}
        if names is None:
            return dict(sorted(scenes.items()))
        unknown = [n for n in names if n not in scenes]
        if unknown:
            raise BevbuildError(
                f"no scene {unknown[0]!r} in {self.version} ({len(scenes)} scenes, e.g. "
                f"{', '.join(sorted(scenes)[:3])})",
                path,
            )
        return {n: scenes[n] for n in sorted(set(names))}

    def _samples(self, wanted: set[str]) -> dict[str, list[tuple[int, str]]]:
        out: dict[str, list[tuple[int, str]]] = {token: [] for token in wanted}
        self._all_samples: set[str] = set()
        keys = ("token", "scene_token", "timestamp")
        for _, (token, scene, timestamp) in _rows(self.table("sample"), keys):
            self._all_samples.add(token)
            if scene in out:
                out[scene].append((int(timestamp), token))
        for rows in out.values():
            rows.sort()
        return out

    def _key_frames(self) -> dict[str, KeyFrame]:
        labels_path = self.table("lidarseg")
        labels = {
            token: (number, filename)
            for number, (token, filename) in _rows(labels_path, ("sample_data_token", "filename"))
        }
        wanted = {token for rows in self.samples.values() for _, token in rows}
        path = self.table("sample_data")
        keys = (
            "token",
            "sample_token",
            "timestamp",
            "ego_pose_token",
            "calibrated_sensor_token",
            "filename",
        )
        out: dict[str, KeyFrame] = {}
        found = 0
        for number, (token, sample, timestamp, ego, cs, filename) in _rows(path, keys):
            if token not in labels:
                continue
            found += 1
            if sample not in self._all_samples:
                raise BevbuildError(
                    f"row {number}: sample_token {sample!r} is not in sample.json", path
                )
            if sample in out:
                raise BevbuildError(
                    f"row {number}: sample {sample!r} has a second labelled LIDAR_TOP sweep", path
                )
            if sample in wanted:
                out[sample] = KeyFrame(sample, int(timestamp), ego, cs, filename, labels[token][1])
            del labels[token]
        if labels:
            token, (number, _) = next(iter(labels.items()))
            raise BevbuildError(
                f"row {number}: sample_data_token {token!r} is not in sample_data.json",
                labels_path,
            )
        return out

    def _poses(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for name, attr in (("ego_pose", "ego_pose"), ("calibrated_sensor", "calibrated_sensor")):
            path = self.table(name)
            wanted = {getattr(k, attr) for k in self.key_frames.values()}
            for number, (token, rotation, translation) in _rows(
                path, ("token", "rotation", "translation")
            ):
                if token in wanted:
                    out[token] = rigid(rotation, translation, path, f"row {number}")
            for k in self.key_frames.values():
                if getattr(k, attr) not in out:
                    raise BevbuildError(
                        f"{name}_token {getattr(k, attr)!r} of the LIDAR_TOP key frame of "
                        f"sample {k.sample!r} is not in {name}.json",
                        path,
                    )
        return out

    def scene_frames(self, name: str) -> tuple[np.ndarray, list[KeyFrame]]:
        """(frame numbers, key frames) of a scene's labelled key frames, in time order."""
        rows = self.samples[self.scenes[name]]
        numbers = [i for i, (_, token) in enumerate(rows) if token in self.key_frames]
        return np.array(numbers, dtype=np.int64), [self.key_frames[rows[i][1]] for i in numbers]


def taxonomy_categories() -> dict[int, str]:
    """lidarseg index -> nuScenes category name, from taxonomy/nuscenes.toml."""
    import tomllib

    from ..resources import taxonomy_dir

    data = tomllib.loads((taxonomy_dir() / "nuscenes.toml").read_text())
    return {int(c["id"]): str(c["category"]) for c in data["classes"]}


class NuScenesScene(SequenceFolder):
    """The labelled key frames of one nuScenes scene, read one sweep at a time."""

    format = "nuscenes"
    taxonomy = "nuscenes"
    shipped_recipe = "nuscenes"

    @classmethod
    def tree(cls, src: Path, names: list[str] | None):
        """Every scene with labelled key frames (a scene named in `names` must have some)."""
        from .notes import warn

        release = NuScenesRelease(src, names, taxonomy_categories())
        scenes = list(release.scenes)
        if names is None:
            unlabelled = [n for n in scenes if not len(release.scene_frames(n)[0])]
            if unlabelled:
                warn(
                    f"{release.table('lidarseg')}: {len(unlabelled)} scene(s) without lidarseg "
                    f"labels not imported ({', '.join(unlabelled[:3])}"
                    + (", ...)" if len(unlabelled) > 3 else ")")
                )
            scenes = [n for n in scenes if n not in unlabelled]
        return [(name, lambda name=name: cls(release, name)) for name in scenes]

    def __init__(self, release: NuScenesRelease | str | Path, scene: str | None = None):
        if not isinstance(release, NuScenesRelease):
            release = NuScenesRelease(
                release, None if scene is None else [scene], taxonomy_categories()
            )
            if scene is None:
                if len(release.scenes) != 1:
                    raise BevbuildError(
                        f"{len(release.scenes)} scenes: import the tree, or name one",
                        release.tables,
                    )
                scene = next(iter(release.scenes))
        super().__init__(release.dataroot)
        self.name = scene
        self.release = release
        self.labels_folder = f"lidarseg/{release.version}"
        self.frames, self.key_frames = release.scene_frames(scene)
        self.labelled = True
        if not self.key_frames:
            raise BevbuildError(
                f"scene {scene!r} has no labelled LIDAR_TOP key frame (lidarseg.json)",
                release.table("lidarseg"),
            )
        for k in self.key_frames:
            for name in (k.points, k.labels):
                if not (self.src / name).is_file():
                    raise BevbuildError(f"missing file of sample {k.sample!r}", self.src / name)
        ego = np.stack([release.poses[k.ego_pose] for k in self.key_frames])
        cs = np.stack([release.poses[k.calibrated_sensor] for k in self.key_frames])
        self.rotations = cs[:, :3, :3]  # LIDAR_TOP axes -> the ego's, per frame
        lidar_origin = np.tile(np.eye(4), (len(cs), 1, 1))
        lidar_origin[:, :3, 3] = cs[:, :3, 3]
        poses = ego @ lidar_origin  # sensor (ego axes) -> global
        self.world_origin = poses[0, :3, 3].copy()
        poses[:, :3, 3] -= self.world_origin
        self.poses = poses
        self.times = np.array([k.timestamp_us for k in self.key_frames], dtype=np.float64) / 1e6
        self.sensor = {**NUSCENES_SENSOR, "mount_height_m": round(float(cs[0, 2, 3]), 6)}

    def __len__(self) -> int:
        return len(self.key_frames)

    def input_files(self) -> list[Path]:
        tables = [self.release.table(t) for t in TABLES]
        return tables + [self.src / f for k in self.key_frames for f in (k.points, k.labels)]

    def describe(self) -> dict:
        return {
            "labelled": True,
            "version": self.release.version,
            "scene_token": self.release.scenes[self.name],
            "world_origin": self.world_origin.tolist(),
            "sensor_axes": "ego (x forward, y left, z up) at the LIDAR_TOP origin",
        }

    def __getitem__(self, i: int) -> SourceFrame:
        k = self.key_frames[i]
        scan, label_file = self.src / k.points, self.src / k.labels
        size = scan.stat().st_size
        if size % POINT_BYTES:
            raise BevbuildError(
                f"size {size} bytes is not a multiple of {POINT_BYTES} "
                "(float32 x, y, z, intensity, ring)",
                scan,
            )
        points = np.fromfile(scan, dtype="<f4").reshape(-1, 5)
        check_finite(points[:, :3], scan)
        xyz = (points[:, :3].astype(np.float64) @ self.rotations[i].T).astype(np.float32)
        n = len(xyz)
        size = label_file.stat().st_size
        if size != n:
            raise BevbuildError(
                f"{size} labels (uint8) for the {n} points of {scan.name}", label_file
            )
        label = np.fromfile(label_file, dtype=np.uint8).astype(np.int64)
        return SourceFrame(
            frame=int(self.frames[i]),
            timestamp=float(self.times[i]),
            pose=self.poses[i],
            xyz=xyz,
            t=sweep_time(xyz, self.sensor["rate_hz"]),
            instance=np.zeros(n, dtype=np.uint32),
            label=label,
            label_file=label_file,
        )
