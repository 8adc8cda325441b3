"""Phase 1, odometry: each sequence's poses (KISS-ICP, Open3D ICP or the log's ground truth),
their errors against ground truth, and the poses its samples are accumulated with.

- `OdometryJob`, `odometry_jobs`: one job a sequence, run by `work.odometry_task`.
- `KissOdometry`, `Open3dOdometry`, `estimate_poses`: sensor->world poses in the frame of the
  first sweep, streaming over the sweeps; `first_motion`: KISS-ICP's motion guess for the
  second sweep, from a small search instead of no motion.
- `travelled`, `trajectory_errors`: distance along a trajectory; ATE and KITTI relative errors.
- `Odometry`, `odometry_entry`, `odometry_fallback`, `write_odometry_report`: each sequence's
  `bev/odometry.json` entry and the poses it is accumulated with (the estimate; ground truth
  where the estimate is flagged and the recipe says so; or none: left out).

Where the log has ground truth, estimated poses are anchored at its first pose, so both live in
the same world frame.

Ground is mostly left out of registration, since planar ground defeats scan matching (its ring
pattern moves with the sensor). It is semantic where the log has it: the classes that are
members of `ground` or `drivable` (for an open-vocabulary point, its most similar class h*), of
which a sparse subsample is registered once the map holds some, to pin pitch and height
(`ground_removal.registration_mask`). Where labels do not say (an import without labels, or a
taxonomy without ground classes), Patchwork++ finds the ground geometrically and a point must
also clear the plane below (`ground_removal`): both follow slopes and keep the base of every
wall, where the plane test z = -mount_height (`non_ground`) alone lets a rising road through.

Errors against ground truth:
- ATE: root mean square of the translation differences after the rigid (rotation and
  translation, no scale) least-squares alignment of the estimate onto the ground truth.
- KITTI relative errors (the KITTI odometry devkit): for every 10th first frame and each
  segment length of 100, 200, ..., 800 m of ground-truth travel (10, 20, ..., 80 m for a
  sequence shorter than 100 m), the error of the estimated relative pose over the segment;
  translation in percent of the length, rotation in degrees per 100 m, averaged.
  `kiss_icp.metrics` computes these too, in float32 with pi as 3.14 and without the short
  segments, so its numbers are close to these, not equal (tests/accumulate/test_odometry.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# ---- the jobs -----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class OdometryJob:
    """Phase 1 of one sequence: its poses, their errors and its label histogram."""

    name: str  # the sequence
    log: str  # the log's folder
    method: str  # one of recipe.ODOMETRY_METHODS
    num_classes: int  # the taxonomy's classes (the histogram's length)
    taxonomy: str  # the recipe's taxonomy (a name, for Taxonomy.load)
    filter_dynamic: bool  # whether to fit the `dynamic` filter's τ
    max_per_class: int  # points per side of that fit (the recipe's [thresholds])
    seed: int  # the recipe's seed (that fit's draw)
    threads: int = 1  # registration threads (one: deterministic poses)
    deskew: bool | None = None  # the recipe's `deskew`; None: whether the log says it is raw
    embeddings: str | None = None  # the recipe's embeddings file, or None


def odometry_jobs(recipe, names: list[str], logs: Path, method: str, num_classes: int):
    """The phase's jobs, one per sequence of `names`, whose logs are in `logs` (absolute)."""
    cfg = recipe.accumulate
    # one registration thread: KISS-ICP's multi-threaded reductions add up in a varying order,
    # so its poses differ from run to run; the workers run sequences in parallel instead (and
    # a Ray task holds one CPU)
    threads = 1
    return [
        OdometryJob(
            name=name,
            log=str(logs / name),
            method=method,
            threads=threads,
            deskew=cfg.deskew,
            num_classes=num_classes,
            taxonomy=recipe.taxonomy,
            embeddings=recipe.embeddings,
            filter_dynamic=cfg.filter_dynamic,
            max_per_class=recipe.thresholds.max_per_class,
            seed=recipe.seed,
        )
        for name in names
    ]


# ---- poses --------------------------------------------------------------------------------


def deskew_points(xyz: np.ndarray, t: np.ndarray, delta: np.ndarray, period: float) -> np.ndarray:
    """Raw sweep -> the sensor frame of the sweep's start (its pose), for a sensor that moves
    by `delta` (this sweep's pose to the next one's) over `period` seconds: a point fired at t
    is moved by the interpolated motion (translation linear, rotation slerp), as the world
    generator and a spinning LiDAR fire them."""
    from scipy.spatial.transform import Rotation

    alpha = np.clip(np.asarray(t, np.float64) / period, 0.0, 1.0)
    rotvec = Rotation.from_matrix(delta[:3, :3]).as_rotvec()
    rot = Rotation.from_rotvec(alpha[:, None] * rotvec[None]).as_matrix()
    out = np.einsum("nij,nj->ni", rot, xyz.astype(np.float64)) + alpha[:, None] * delta[:3, 3]
    return out.astype(np.float32)


def kiss_icp_config(max_range: float, threads: int = 1, deskew: bool = False):
    """KISS-ICP's configuration for a sensor of `max_range` (m): its defaults, but every point
    within range, a voxel of a hundredth of the range, and half its map density."""
    from kiss_icp.config import load_config

    config = load_config(None)
    config.data.max_range = float(max_range)
    config.data.min_range = 0.0
    config.data.deskew = bool(deskew)
    config.mapping.voxel_size = float(max_range) / 100.0
    # half KISS-ICP's default map density (20 points a voxel): its nearest-neighbour search, most
    # of phase 1, scans half the points, and the relative error is no worse (docs/world.md)
    config.mapping.max_points_per_voxel = 10
    config.registration.max_num_threads = int(threads)
    return config


def _half(delta: np.ndarray) -> np.ndarray:
    """The motion halfway along `delta` (translation halved, rotation slerped)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    rotvec = Rotation.from_matrix(delta[:3, :3]).as_rotvec()
    out[:3, :3] = Rotation.from_rotvec(0.5 * rotvec).as_matrix()
    out[:3, 3] = 0.5 * delta[:3, 3]
    return out


_NO_TIMES = np.zeros(0)  # KISS-ICP's timestamps where it does not deskew


class KissOdometry:
    """KISS-ICP, one sweep (its non-ground points) at a time.

    The second sweep is registered from the best of a small search of motions (`first_motion`),
    not from KISS-ICP's first guess of none, from which an ego already at highway speed locks
    onto standing still.

    With `deskew` (raw sweeps), KISS-ICP's own motion compensation by point time: it registers
    each sweep in the sensor frame of mid-sweep, so the pose returned is moved back by half the
    sweep's motion to the sweep's start, the log's pose convention.
    """

    SEARCH_FIRST_MOTION = True

    def __init__(self, max_range: float, threads: int = 1, deskew: bool = False):
        from kiss_icp.kiss_icp import KissICP

        self.icp = KissICP(kiss_icp_config(max_range, threads, deskew))
        self.deskew = deskew
        self.search = self.SEARCH_FIRST_MOTION  # until the first sweep registered against a map

    def register(self, xyz: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        """The pose of a sweep from its points to register (non-ground) and their times
        (None without `deskew`: KISS-ICP does not use them then)."""
        points = np.ascontiguousarray(xyz, dtype=np.float64)
        if t is None and self.deskew:
            raise ValueError("deskewing needs the points' times")
        times = _NO_TIMES if t is None else np.ascontiguousarray(t, dtype=np.float64)
        if len(points) < 10:  # nothing to match: constant-velocity prediction
            self.icp.last_pose = self.icp.last_pose @ self.icp.last_delta
        else:
            if self.search and not self.icp.local_map.empty():
                self.icp.last_delta = first_motion(self.icp, points, times)
                self.search = False
            self.icp.register_frame(points, times)
        pose = self.icp.last_pose.copy()
        if self.deskew:
            pose = pose @ np.linalg.inv(_half(self.icp.last_delta))
        return pose


class Open3dOdometry:
    """Point-to-plane ICP (Open3D), the paper's method (eq. 4-6), against a local map.

    Each sweep (voxel-downsampled, normals from its own points) is registered against the
    union of the last MAP_SWEEPS registered sweeps, downsampled again, starting from the
    constant-velocity prediction, with a Tukey kernel against the moving traffic. A local map,
    not the paper's frame-to-frame matching: each sweep's ring pattern on curved and sloping
    surfaces biases a single step, the same way every step.
    """

    MAP_SWEEPS = 10

    def __init__(self, max_range: float, voxel: float | None = None):
        from collections import deque

        from ..open3d_loader import open3d

        self.o3d = open3d()
        self.voxel = voxel or max(0.2, max_range / 320.0)
        self.map: deque = deque(maxlen=self.MAP_SWEEPS)  # (points, normals), world frame
        self.pose = np.eye(4)
        self.delta = np.eye(4)

    def _cloud(self, xyz: np.ndarray):
        o3d = self.o3d
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
        pc = pc.voxel_down_sample(self.voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * self.voxel, max_nn=20))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    def _local_map(self):
        o3d = self.o3d
        points = np.concatenate([p for p, _ in self.map])
        normals = np.concatenate([n for _, n in self.map])
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        pc.normals = o3d.utility.Vector3dVector(normals)
        return pc.voxel_down_sample(self.voxel)

    def register(self, xyz: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        reg = self.o3d.pipelines.registration
        cloud = self._cloud(xyz)
        pose = self.pose @ self.delta  # constant velocity
        if self.map and len(cloud.points) >= 10:
            result = reg.registration_icp(
                cloud,
                self._local_map(),
                4 * self.voxel,
                pose,
                reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=2 * self.voxel)),
                reg.ICPConvergenceCriteria(max_iteration=30),
            )
            pose = np.asarray(result.transformation)
        self.delta = np.linalg.inv(self.pose) @ pose
        self.pose = pose
        if len(cloud.points):
            rot, shift = pose[:3, :3], pose[:3, 3]
            self.map.append(
                (np.asarray(cloud.points) @ rot.T + shift, np.asarray(cloud.normals) @ rot.T)
            )
        return pose.copy()


def make_odometry(
    method: str, max_range: float, threads: int = 1, deskew_period: float | None = None
):
    """The registration of `method` ("kiss-icp" | "open3d"), one sweep at a time."""
    if method == "kiss-icp":
        return KissOdometry(max_range, threads, deskew=bool(deskew_period))
    if method == "open3d":  # raw sweeps are registered as they are
        return Open3dOdometry(max_range)
    raise ValueError(f"no odometry {method!r}")


def estimate_poses(
    frames: Iterable,
    method: str,
    max_range: float,
    mount_height: float,
    *,
    threads: int = 1,
    deskew_period: float | None = None,
    select: Callable[[object], np.ndarray] | None = None,
    on_frame: Callable[[object], None] | None = None,
) -> np.ndarray:
    """(N, 4, 4) sensor->world poses relative to the first sweep, streaming over `frames`
    (objects with `.xyz` and `.t`; `.t` may be None without `deskew_period`). `select(frame)`
    is the (N,) mask of the points to register; without `select`, or for a sweep where it
    keeps every point (labels that mark nothing as ground), Patchwork++ removes the ground.
    With `deskew_period` (s, the sweep period) raw sweeps are motion-compensated by their
    point times (KISS-ICP; Open3D ICP registers sweeps as they are, as the paper did, against
    its local map). `on_frame(frame)` is called for each, after registration. `threads`:
    KISS-ICP's registration threads; 1 (the default) gives the same poses to the last bit on
    every run, 0 (all cores) does not: its multi-threaded reductions add up in a varying
    order."""
    from threadpoolctl import threadpool_limits

    # one BLAS thread (the ground's plane fit): the workers run sequences in parallel instead
    with threadpool_limits(limits=1, user_api="blas"):
        return _estimate_poses(
            frames,
            make_odometry(method, max_range, threads, deskew_period),
            mount_height,
            max_range,
            select,
            on_frame,
        )


def _estimate_poses(frames, odo, mount_height, max_range, select, on_frame) -> np.ndarray:
    geometric = None  # Patchwork++, made on the first sweep whose labels say nothing
    poses: list[np.ndarray] = []
    for frame in frames:
        keep = select(frame) if select is not None else None
        if keep is None or keep.all():  # no point labelled ground: find it geometrically
            if geometric is None:
                from .ground_removal import PatchworkGround

                geometric = PatchworkGround(mount_height, max_range)
            keep = geometric.mask(frame.xyz)
        # by index, not by mask: the same points, faster than xyz[keep] (and t[keep])
        idx = np.flatnonzero(keep)
        t = None if frame.t is None else frame.t.take(idx)
        poses.append(odo.register(frame.xyz.take(idx, axis=0), t))
        if on_frame is not None:
            on_frame(frame)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


# ---- KISS-ICP's first motion --------------------------------------------------------------
# KISS-ICP predicts each sweep's motion by the last one, and its first prediction is no motion.
# An ego already at speed, on a road whose posts alias the step and among traffic that agrees
# with standing still, can settle there and carry the wrong speed on. So the second sweep is
# registered coarsely from several guesses (none, and horizontal steps in 8 directions: a sensor
# need not face forward), and the pose that leaves the largest share of the sweep within half
# a voxel of the map is KISS-ICP's first motion guess, which its own registration then refines.
# Where the guess of no motion reaches that pose too, KISS-ICP keeps its own first guess. No
# ground truth, and the same result on every run (one thread, a fixed list of guesses).

SEARCH_MAX_STEP_M = 6.0  # per sweep: 60 m/s at 10 Hz
SEARCH_STEP_M = 1.0  # between guesses in a direction: well within one registration's reach
SEARCH_DIRECTIONS = 8
SEARCH_ITERATIONS = 10  # a coarse registration from each guess; KISS-ICP refines the best one
SEARCH_SAME_M = 0.1  # of a voxel: the best guess's pose is the no-motion guess's


def first_motion_guesses(
    max_step: float = SEARCH_MAX_STEP_M,
    step: float = SEARCH_STEP_M,
    directions: int = SEARCH_DIRECTIONS,
) -> np.ndarray:
    """(K, 4, 4) sensor motions to register the second sweep from: none first, then
    horizontal steps of `step`, 2 `step`, ... `max_step` in each direction, nearest first."""
    out = [np.eye(4)]
    angles = 2 * np.pi * np.arange(directions) / directions
    for length in np.arange(step, max_step + 1e-9, step):
        for angle in angles:
            guess = np.eye(4)
            guess[:2, 3] = length * np.cos(angle), length * np.sin(angle)
            out.append(guess)
    return np.stack(out)


def map_fitness(source: np.ndarray, pose: np.ndarray, tree, threshold: float) -> float:
    """The share of `source` (sensor frame) within `threshold` of the map (`tree`) at `pose`."""
    dist, _ = tree.query(source @ pose[:3, :3].T + pose[:3, 3], distance_upper_bound=threshold)
    return float(np.mean(dist < threshold))


def first_motion(icp, points: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """The motion from the sweep `icp` (a `kiss_icp.kiss_icp.KissICP`) has registered to the
    sweep of `points` (float64, the points to register) that fits its map best, from each of
    `first_motion_guesses()`: to set as `icp.last_delta` before
    `icp.register_frame(points, timestamps)`."""
    from kiss_icp.registration import Registration
    from scipy.spatial import cKDTree

    coarse = Registration(SEARCH_ITERATIONS, icp.config.registration.convergence_criterion, 1)
    frame = icp.preprocessor.preprocess(points, timestamps, np.eye(4))
    source, _ = icp.voxelize(frame)  # the points KISS-ICP registers
    voxel = icp.config.mapping.voxel_size
    tree = cKDTree(icp.local_map.point_cloud())
    poses, fits = [], []
    for guess in first_motion_guesses():
        pose = coarse.align_points_to_map(
            points=source,
            voxel_map=icp.local_map,
            initial_guess=icp.last_pose @ guess,
            max_correspondance_distance=3 * voxel,
            kernel=voxel,
        )
        poses.append(pose)
        fits.append(map_fitness(source, pose, tree, 0.5 * voxel))
    best = poses[int(np.argmax(fits))]  # a tie keeps the nearer guess
    if np.linalg.norm(best[:3, 3] - poses[0][:3, 3]) < SEARCH_SAME_M * voxel:
        return np.eye(4)  # where no motion leads there too, KISS-ICP starts as it always did
    return np.linalg.inv(icp.last_pose) @ best


# ---- trajectory errors ---------------------------------------------------------------------


def travelled(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative distance (m) along the sensor positions, 0 at the first frame."""
    if len(poses) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """`poses` moved so that the first is the identity."""
    return np.linalg.inv(poses[0]) @ poses


def align_rigid(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising sum |R source_i + t - target_i|^2 (Kabsch/Umeyama without scale)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    cov = (target - mu_t).T @ (source - mu_s) / len(source)
    u, _, vt = np.linalg.svd(cov)
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ d @ vt
    return rot, mu_t - rot @ mu_s


def absolute_trajectory_error(gt: np.ndarray, est: np.ndarray) -> float:
    """RMSE (m) of the estimated positions after rigid alignment onto the ground truth."""
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    rot, t = align_rigid(p_est, p_gt)
    diff = p_est @ rot.T + t - p_gt
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def _rotation_angle(r: np.ndarray) -> np.ndarray:
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def kitti_relative_errors(
    gt: np.ndarray, est: np.ndarray, step: int = 10, lengths: Iterable[float] | None = None
) -> tuple[float, float]:
    """(translation %, rotation deg per 100 m): the KITTI odometry devkit's segment errors.

    NaN when the sequence is too short for any segment.
    """
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    if lengths is None:
        base = 100.0 if dist[-1] >= 100.0 else 10.0
        lengths = base * np.arange(1, 9)
    t_err, r_err = [], []
    firsts = np.arange(0, len(gt), step)
    for length in lengths:
        # the first frame whose travel from `first` exceeds `length` (devkit semantics)
        last = np.searchsorted(dist, dist[firsts] + length, side="right")
        ok = last < len(gt)
        if not ok.any():
            continue
        f, la = firsts[ok], last[ok]
        d_gt = np.linalg.inv(gt[f]) @ gt[la]
        d_est = np.linalg.inv(est[f]) @ est[la]
        err = np.linalg.inv(d_est) @ d_gt
        t_err.append(np.linalg.norm(err[:, :3, 3], axis=1) / length)
        r_err.append(_rotation_angle(err[:, :3, :3]) / length)
    if not t_err:
        return float("nan"), float("nan")
    t_all, r_all = np.concatenate(t_err), np.concatenate(r_err)
    return float(t_all.mean() * 100.0), float(np.degrees(r_all.mean()) * 100.0)


def trajectory_errors(gt: np.ndarray, est: np.ndarray) -> dict:
    """ATE and KITTI relative errors of `est` against `gt` (both (N, 4, 4))."""
    t_pct, r_deg = kitti_relative_errors(gt, est)
    return {
        "ate_rmse_m": absolute_trajectory_error(gt, est),
        "rel_translation_pct": t_pct,
        "rel_rotation_deg_per_100m": r_deg,
    }


# ---- what the stage does with them --------------------------------------------------------


@dataclass
class Odometry:
    """The phase's outcome: every sequence's task result and odometry.json entry, the
    poses to accumulate with, those left out, those an earlier run had done, its seconds."""

    results: dict[str, dict]
    entries: dict[str, dict] = field(default_factory=dict)
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    excluded: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def decide(self, name: str, method: str, cfg) -> None:
        """The poses of a sequence whose odometry is in, or that it is left out."""
        entry, used = odometry_entry(self.results[name], method, cfg)
        self.entries[name] = entry
        if used is None:
            self.excluded.append(name)
        else:
            self.poses[name] = used


def _finite(value):
    return None if value is None or not math.isfinite(value) else float(value)


def odometry_entry(r: dict, method: str, cfg) -> tuple[dict, np.ndarray | None]:
    """The odometry.json entry of one sequence and the poses to accumulate with (None: left
    out)."""
    errors = r["errors"] or {}
    entry = {
        "ate_rmse_m": _finite(errors.get("ate_rmse_m")),
        "rel_translation_pct": _finite(errors.get("rel_translation_pct")),
        "rel_rotation_deg_per_100m": _finite(errors.get("rel_rotation_deg_per_100m")),
        "method": method,
        "frames": int(r["frames"]),
        "frames_per_s": r["frames"] / r["seconds"] if method != "gt" and r["seconds"] else None,
        "flagged": False,
        "used": method,
    }
    poses = r["gt"] if method == "gt" else r["estimate"]
    rel = entry["rel_translation_pct"]
    if method != "gt" and rel is not None and rel > cfg.max_rel_translation_pct:
        entry["flagged"] = True
        if cfg.on_bad_odometry == "gt":
            entry["used"], poses = "gt", r["gt"]
        else:
            entry["used"], poses = "excluded", None
    entry["path_length_m"] = (
        float(travelled(poses)[-1]) if poses is not None and len(poses) else None
    )
    return entry, poses


def odometry_fallback(entries: dict[str, dict]) -> list[str]:
    """Sorted names of the sequences whose estimated poses were flagged and replaced by the
    log's ground truth (`on_bad_odometry = "gt"`)."""
    return sorted(n for n, e in entries.items() if e["method"] != "gt" and e["used"] == "gt")


def write_odometry_report(path: Path, entries: dict[str, dict]) -> None:
    """Merge `entries` into `bev/odometry.json` (the entries of other sequences stay)."""
    import json

    from ..atomic import write_json

    merged = {}
    if path.is_file():
        try:
            merged = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            merged = {}
    merged.update(entries)
    write_json(path, merged)
