"""Odometry (KISS-ICP, Open3D ICP, or the log's ground truth) and trajectory errors.

Estimated poses are sensor->world 4x4 matrices in the frame of the first sweep; where the log
has ground truth they are anchored at its first pose, so both live in the same world frame.

Ground is mostly left out of registration: planar ground defeats scan matching (the ring
pattern moves with the sensor). Ground is semantic where the log has it: the classes that are
members of `ground` or `drivable` (for an open-vocabulary point, its most similar class h*);
of it, one point per 2 m cube is registered from the 11th sweep on where the sweep's ground
is not an exact plane, which pins pitch and height (`ground_removal.registration_mask`). Where
labels do not say (an import without labels: every point `unlabeled`, so the semantic test
keeps every point of a sweep; or a taxonomy without ground classes), Patchwork++ finds the
ground geometrically, and a point must also clear the plane below (`ground_removal.py`).
Both follow slopes and keep the base of every wall; on a sloping generated town the plane
test z = -mount_height (`non_ground`) alone let the rising road through and KISS-ICP drifted
(21 % against 0.6 %).

Errors against ground truth:
- ATE: root mean square of the translation differences after the rigid (rotation and
  translation, no scale) least-squares alignment of the estimate onto the ground truth.
- KITTI relative errors (the KITTI odometry devkit): for every 10th first frame and each
  segment length of 100, 200, ..., 800 m of ground-truth travel (10, 20, ..., 80 m for a
  sequence shorter than 100 m), the error of the estimated relative pose over the segment;
  translation in percent of the length, rotation in degrees per 100 m, averaged.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np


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
    from kiss_icp.config import load_config

    config = load_config(None)
    config.data.max_range = float(max_range)
    config.data.min_range = 0.0
    config.data.deskew = bool(deskew)
    config.mapping.voxel_size = float(max_range) / 100.0
    # half KISS-ICP's default map density (20 points a voxel): its nearest-neighbour search, 61 %
    # of phase 1, scans half the points (8-18 % less CPU a sweep of 32 and 64 beams), and the
    # relative translation error was lower on all 30 logs measured (the 5 paper logs, the 8
    # quickstart sequences, 12 scenario logs, 16-beam and raw sweeps; docs/world.md)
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

    The second sweep is registered from the best of a small search of motions
    (`initial_motion.first_motion`), not from KISS-ICP's first guess of none: a highway ego
    already at speed locked onto standing still from it (86-100 % on highway seeds 1, 2, merge 1).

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
                from .initial_motion import first_motion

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
    constant-velocity prediction, with a Tukey kernel against the moving traffic. Frame to
    frame, as the paper did, it drifted 2.2-3.0 % on the quickstart towns: each sweep's
    ring pattern on curved and sloping surfaces biased each step a little, in the same way.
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
    order (poses differ by up to ~1e-14)."""
    from threadpoolctl import threadpool_limits

    # one BLAS thread (the ground's plane fit): two on a busy 2-core machine only wait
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
        # by index, not by mask: a fifth of the time of xyz[keep] (and of t[keep])
        idx = np.flatnonzero(keep)
        t = None if frame.t is None else frame.t.take(idx)
        poses.append(odo.register(frame.xyz.take(idx, axis=0), t))
        if on_frame is not None:
            on_frame(frame)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


# ---- trajectory errors ---------------------------------------------------------------------


def relative_to_first(poses: np.ndarray) -> np.ndarray:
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
