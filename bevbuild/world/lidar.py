"""A spinning semantic LiDAR ray-cast with Open3D's `RaycastingScene`.

The sensor fires `channels` beams spread evenly over the vertical field of view, at
`azimuth_steps` columns per revolution, clockwise from straight behind (the seam is behind
the vehicle, as on a roof-mounted spinning sensor). Column k fires at t = k / (steps · rate)
into the sweep, from where the sensor is at that instant (its pose interpolated between this
sweep's and the next one's), so the scan has real rolling-shutter motion.

Moving objects (vehicles, pedestrians) are boxes intersected analytically, each posed where
it is at the instant the ray fires (linearly between its poses at the sweep's start and
end); only the columns whose plane of rays meets an object's box are tested, and of their
rays those whose static hit lies beyond the object.

Points are written in the sensor frame of the sweep's pose (motion compensated: the
world point is exact for that pose) unless `motion_compensated` is off, in which case each
point is in the sensor frame at its own firing time, as a raw sensor reports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .bodies import SIZE, body_parts
from .mesh import Mesh

MIN_RANGE_M = 0.5
FAN_MARGIN_M = 0.05  # slack of the column-plane test (float32 rays are off it by < 1e-4 m)


@dataclass
class Sweep:
    xyz: np.ndarray  # (N, 3) float32, sensor frame
    t: np.ndarray  # (N,) float32, seconds since the sweep started
    label: np.ndarray  # (N,) uint16
    instance: np.ndarray  # (N,) uint32


@dataclass
class DynamicObjects:
    """Moving objects during one sweep: each one's pose at the sweep's start (row 0) and at
    its end (row 1); in between they move linearly."""

    label: np.ndarray  # (K,) uint16: CAR, TRUCK, BUS or PEDESTRIAN
    instance: np.ndarray  # (K,) uint32
    x: np.ndarray  # (2, K) world, of the object's ground point
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray

    def subset(self, keep: np.ndarray) -> DynamicObjects:
        return DynamicObjects(
            self.label[keep], self.instance[keep],
            self.x[:, keep], self.y[:, keep], self.z[:, keep], self.yaw[:, keep],
        )  # fmt: skip


class StaticScene:
    """The static mesh in a RaycastingScene, with its per-triangle labels and instances."""

    def __init__(self, mesh: Mesh):
        from ..open3d_loader import open3d

        self.o3d = open3d()
        self.mesh = mesh
        self.scene = self.o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            self.o3d.core.Tensor(mesh.vertices), self.o3d.core.Tensor(mesh.triangles)
        )

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t_hit, primitive id) of (N, 6) float32 rays; inf where nothing is hit."""
        # nthreads=0: Open3D's default, all cores; from_numpy: the rays are not copied
        out = self.scene.cast_rays(self.o3d.core.Tensor.from_numpy(rays), nthreads=0)
        return out["t_hit"].numpy(), out["primitive_ids"].numpy()


def _pose_from(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = position
    return m


class Lidar:
    def __init__(self, sensor):
        self.sensor = sensor
        ch, steps = sensor.channels, sensor.azimuth_steps
        lo, hi = sensor.vertical_fov_deg
        elevation = np.deg2rad(np.linspace(lo, hi, ch) if ch > 1 else [(lo + hi) / 2])
        self.azimuth = np.pi - 2 * np.pi * np.arange(steps) / steps  # clockwise from behind
        ce, se = np.cos(elevation), np.sin(elevation)
        ca, sa = np.cos(self.azimuth), np.sin(self.azimuth)
        # (steps, channels, 3): rays are ordered by firing time, column after column
        self.dirs = np.stack(
            [ca[:, None] * ce[None], sa[:, None] * ce[None], np.broadcast_to(se, (steps, ch))],
            -1,
        ).astype(np.float32)
        self._dirs_t = np.ascontiguousarray(self.dirs.reshape(-1, 3).T)
        self.period = 1.0 / sensor.rate_hz
        self.column_time = np.arange(steps) / steps * self.period
        self.ray_time = np.repeat(self.column_time, ch).astype(np.float32)
        # a column's rays lie in the plane of its azimuth and the sensor's up axis (sensor frame)
        self._fwd = np.stack([ca, sa, np.zeros(steps)], 1)
        self._normal = np.stack([-sa, ca, np.zeros(steps)], 1)
        # per label: the boxes of its body and its bounding radius
        self._radius = np.zeros(256)
        self._bounds = np.zeros((3, 2, 2, 256))  # axis, part, (low, high), label
        self._part_ok = np.zeros((2, 256), bool)
        self._extent = np.zeros((3, 2, 256))  # axis, (low, high), label: all parts, grown
        for lab, (length, width, _height) in SIZE.items():
            cx, cy, z0, z1, pl, pw = body_parts(lab).T
            self._bounds[0, :, :, lab] = np.stack([cx - pl / 2, cx + pl / 2], 1)
            self._bounds[1, :, :, lab] = np.stack([cy - pw / 2, cy + pw / 2], 1)
            self._bounds[2, :, :, lab] = np.stack([z0, z1], 1)
            self._part_ok[:, lab] = pl > 0
            box = self._bounds[..., lab][:, pl > 0]  # (axis, part, low/high)
            self._extent[:, 0, lab] = box[:, :, 0].min(1) - FAN_MARGIN_M
            self._extent[:, 1, lab] = box[:, :, 1].max(1) + FAN_MARGIN_M
            self._radius[lab] = math.hypot(length, width) / 2 + 0.2

    def column_poses(self, pose0: np.ndarray, pose1: np.ndarray):
        """Sensor position (steps, 3) and rotation (steps, 3, 3) at each column's firing time."""
        alpha = self.column_time / self.period
        p = pose0[:3, 3][None] + alpha[:, None] * (pose1[:3, 3] - pose0[:3, 3])[None]
        rel = Rotation.from_matrix(pose0[:3, :3].T @ pose1[:3, :3]).as_rotvec()
        r = pose0[:3, :3][None] @ Rotation.from_rotvec(alpha[:, None] * rel[None]).as_matrix()
        return p, r

    @property
    def n_rays(self) -> int:
        return self.sensor.azimuth_steps * self.sensor.channels

    def rays(self, pose0: np.ndarray, pose1: np.ndarray, out: np.ndarray | None = None):
        """A sweep's (steps * channels, 6) float32 rays (origin, direction) in firing order,
        and the sensor position and rotation at each column's firing time (`column_poses`).
        `out`: an (steps * channels, 6) float32 array to write the rays into."""
        steps, ch = self.sensor.azimuth_steps, self.sensor.channels
        origin, rot = self.column_poses(pose0, pose1)
        if out is None:
            rays = np.empty((steps, ch, 6), np.float32)
        else:
            rays = out.reshape(steps, ch, 6)
        np.matmul(self.dirs, rot.transpose(0, 2, 1).astype(np.float32), out=rays[..., 3:])
        for axis, coord in enumerate(origin.astype(np.float32).T):  # faster than a broadcast
            rays[..., axis] = coord[:, None]
        return rays.reshape(-1, 6), origin, rot

    def scan(
        self,
        static: StaticScene,
        pose0: np.ndarray,
        pose1: np.ndarray,
        objects: DynamicObjects | None,
        rng: np.random.Generator,
    ) -> Sweep:
        """One sweep from pose0 (this sweep's start) towards pose1 (the next sweep's start),
        with the moving objects' poses at the same two instants."""
        rays, origin, rot = self.rays(pose0, pose1)
        t_hit, prim = static.cast(rays)
        return self.finish(static.mesh, pose0, (rays, origin, rot), t_hit, prim, objects, rng)

    def finish(
        self,
        mesh: Mesh,
        pose0: np.ndarray,
        rays_of_sweep: tuple[np.ndarray, np.ndarray, np.ndarray],
        t_hit: np.ndarray,
        prim: np.ndarray,
        objects: DynamicObjects | None,
        rng: np.random.Generator,
    ) -> Sweep:
        """The sweep from its rays (`rays_of_sweep`: rays, origin, rotation) and their cast on the
        static mesh (t_hit, which this changes where a moving object is nearer, and the
        primitive ids): the moving objects, dropout, range noise, labels."""
        sensor = self.sensor
        rays, origin, rot = rays_of_sweep
        moving = self._hit_moving(rays, origin, rot, objects, t_hit)

        keep = (t_hit < sensor.max_range_m) & (t_hit > MIN_RANGE_M)
        if sensor.dropout > 0:
            keep &= rng.random(len(rays), dtype=np.float32) >= sensor.dropout
        idx = np.flatnonzero(keep)
        r = t_hit.take(idx)
        if sensor.range_noise_m > 0:
            r += np.float32(sensor.range_noise_m) * rng.standard_normal(len(idx), np.float32)
        # coordinates as (3, n) rows, numpy being slow on many short (n, 3) rows; the rays
        # are gathered as whole rows first, which is faster than gathering (6, N) columns
        if sensor.motion_compensated:
            kept = rays.take(idx, axis=0).T  # (6, n)
            world = np.multiply(kept[3:], r, out=np.empty((3, len(idx)), np.float32))
            world += kept[:3]
            world -= pose0[:3, 3:4].astype(np.float32)
            xyz = pose0[:3, :3].T.astype(np.float32) @ world
        else:
            xyz = self._dirs_t.take(idx, axis=1) * r
        # misses carry an invalid primitive id, clipped: a miss kept here was a moving object's
        hit = prim.take(idx)
        label = mesh.label.take(hit, mode="clip")
        instance = mesh.instance.take(hit, mode="clip")
        if moving is not None:
            ray, moving_label, moving_instance = moving
            kept_ray = keep.take(ray)
            at = np.searchsorted(idx, ray[kept_ray])
            label[at] = moving_label[kept_ray]
            instance[at] = moving_instance[kept_ray]
        # xyz as an (n, 3) view of the (3, n) rows: the log's x, y, z columns without a copy
        return Sweep(xyz=xyz.T, t=self.ray_time.take(idx), label=label, instance=instance)

    def _candidate_columns(self, objects: DynamicObjects, origin, rot):
        """(object, column) pairs where the column's beam can meet the object.

        The beam turns once per sweep while an object's bearing changes little: the column
        that crosses it solves pi - 2 pi a = bearing(a) with the bearing linear in the sweep
        fraction a; around it, the object's angular half-width (and a margin for the
        bearing's curvature) in columns.
        """
        steps = self.sensor.azimuth_steps
        bearing, dist = [], []
        for end, col in ((0, 0), (1, steps - 1)):
            dx = objects.x[end] - origin[col, 0]
            dy = objects.y[end] - origin[col, 1]
            yaw = math.atan2(rot[col, 1, 0], rot[col, 0, 0])
            bearing.append(np.arctan2(dy, dx) - yaw)
            dist.append(np.hypot(dx, dy))
        b0 = (bearing[0] + np.pi) % (2 * np.pi) - np.pi
        turn = (bearing[1] - bearing[0] + np.pi) % (2 * np.pi) - np.pi
        radius = self._radius[objects.label]
        d_min = np.minimum(dist[0], dist[1])
        half = np.arcsin(np.clip(radius / np.maximum(d_min, 1e-3), 0, 1))
        half += 0.01 + 0.25 * np.abs(turn)
        width = half / (2 * np.pi) * steps + 1.5
        kk, lo, hi = [], [], []
        for m in (-1, 0, 1):
            cross = (np.pi - b0 + 2 * np.pi * m) / (2 * np.pi + turn) * steps
            ok = (cross + width >= 0) & (cross - width <= steps - 1)
            kk.append(np.flatnonzero(ok))
            lo.append(np.clip(np.floor(cross - width), 0, steps - 1)[ok])
            hi.append(np.clip(np.ceil(cross + width), 0, steps - 1)[ok])
        kk, lo, hi = np.concatenate(kk), np.concatenate(lo), np.concatenate(hi)
        inside = d_min[kk] <= radius[kk] + 0.5  # all around the sensor: every column
        lo[inside], hi[inside] = 0, steps - 1
        n = (hi - lo + 1).astype(np.int64)
        pair = np.repeat(np.arange(len(kk)), n)
        cols = lo[pair].astype(np.int64) + (np.arange(int(n.sum())) - (np.cumsum(n) - n)[pair])
        k = kk[pair]
        # one pair per (object, column), even where ranges overlap
        key = np.unique(k * steps + cols)
        return key // steps, key % steps

    def _hit_moving(self, rays, origin, rot, objects, t_hit):
        """Intersect the rays with the moving objects' boxes, each posed exactly where it is
        when the ray fires. Only the columns whose plane of rays meets the object (as seen
        from the sensor at that instant) are tested, and of those the rays whose static hit
        is beyond the object's nearest extent. Where a box is nearer than t_hit
        (and in range), t_hit is set to it; returns those rays (ascending) with the objects'
        labels and instances (None: no such ray)."""
        if objects is None or not len(objects.label):
            return None
        sensor = self.sensor
        ch = sensor.channels
        # objects that can come within range during the sweep (they move < 5 m in it)
        d0 = np.hypot(objects.x[0] - origin[0, 0], objects.y[0] - origin[0, 1])
        reach = sensor.max_range_m + self._radius[objects.label] + 5.0
        if not (d0 < reach).all():
            objects = objects.subset(d0 < reach)
            if not len(objects.label):
                return None
        a = self.column_time / self.period  # (steps,) fraction of the sweep
        kk, cc = self._candidate_columns(objects, origin, rot)
        if not len(kk):
            return None
        # each candidate (object, column): the object where it is when the column fires
        x = objects.x[0][kk] + a[cc] * (objects.x[1] - objects.x[0])[kk]
        y = objects.y[0][kk] + a[cc] * (objects.y[1] - objects.y[0])[kk]
        d = np.hypot(x - origin[cc, 0], y - origin[cc, 1])
        r = self._radius[objects.label[kk]]
        near = d < sensor.max_range_m + r
        kk, cc, x, y, d, r = kk[near], cc[near], x[near], y[near], d[near], r[near]
        # every beam of a column that meets the object is tested (an elevation band in the
        # world frame missed real returns where the sensor is tilted on a slope); rays whose
        # static hit is nearer than the object are dropped below
        z0 = objects.z[0][kk] + a[cc] * (objects.z[1] - objects.z[0])[kk]
        labels = objects.label[kk]
        b0 = np.zeros(len(kk), np.int64)
        n = np.full(len(kk), ch, np.int64)
        # each pair where the object is when its column fires: heading and its cos, sin
        dyaw = (objects.yaw[1] - objects.yaw[0] + np.pi) % (2 * np.pi) - np.pi
        yaw = objects.yaw[0][kk] + a[cc] * dyaw[kk]
        cos, sin = np.cos(yaw), np.sin(yaw)
        meets = self._fan_meets(cc, x, y, z0, cos, sin, labels, origin, rot)
        n = np.where(meets, np.maximum(n, 0), 0)
        total = int(n.sum())
        if not total:
            return None
        # the rays to test, pair by pair, the pairs grouped by label so that each group's boxes
        # are constants; `pair` is each ray's pair
        by_label = np.argsort(labels, kind="stable")
        n_sorted = n[by_label]
        pair = np.repeat(by_label, n_sorted)
        first = np.repeat(np.cumsum(n_sorted) - n_sorted, n_sorted)
        ray = cc[pair] * ch + b0[pair] + (np.arange(total) - first)
        # a box nearer than the static hit is at least d - r away: rays that hit the static
        # world before that (the road in front of a car, say) cannot see the object
        t_static = t_hit.take(ray)
        seen = t_static > (d - r - FAN_MARGIN_M).take(pair)
        ray, pair, t_static = ray[seen], pair[seen], t_static[seen]
        r6 = rays.take(ray, axis=0).T.astype(np.float64, order="C")  # (6, P): long rows
        best = np.empty(len(ray))
        ray_label = labels.take(pair)  # ascending
        for lab in np.unique(ray_label):
            i0, i1 = np.searchsorted(ray_label, [lab, lab + 1])
            best[i0:i1] = self._nearest_box(r6[:, i0:i1], pair[i0:i1], x, y, z0, cos, sin, lab)
        better = best < np.minimum(t_static, sensor.max_range_m)
        if not better.any():
            return None
        ray, best, k = ray[better], best[better], kk[pair[better]]
        order = np.lexsort((k, best, ray))  # nearest object per ray first (ties: the first object)
        ray, best, k = ray[order], best[order], k[order]
        first_of_ray = np.concatenate([[True], ray[1:] != ray[:-1]])
        ray, best, k = ray[first_of_ray], best[first_of_ray], k[first_of_ray]
        t_hit[ray] = best
        return ray, objects.label[k], objects.instance[k]

    def _fan_meets(self, cc, x, y, z0, cos, sin, labels, origin, rot) -> np.ndarray:
        """Whether the rays of column cc can meet the object at (x, y, z0) heading (cos, sin).
        A column's rays lie in one plane through its origin (spanned by its azimuth and the
        sensor's up axis) and go forward in it: a plane with all eight corners of the object's
        bounding box (grown by FAN_MARGIN_M) on one side, or all of them behind, means no ray of
        the column hits (exact up to the float32 rays, which stray < 1e-4 m from the plane)."""
        fwd = np.einsum("pij,pj->pi", rot[cc], self._fwd[cc])  # world, per pair
        normal = np.einsum("pij,pj->pi", rot[cc], self._normal[cc])
        ext = self._extent[:, :, labels]  # (axis, low/high, pair)
        bx = ext[0][[0, 1, 1, 0]]  # (corner, pair): the footprint's four corners
        by = ext[1][[0, 0, 1, 1]]
        cx = x - origin[cc, 0] + cos * bx - sin * by  # corners from the column's origin
        cy = y - origin[cc, 1] + sin * bx + cos * by
        cz = z0 - origin[cc, 2] + ext[2]  # (low/high, pair)
        side = normal[:, 0] * cx + normal[:, 1] * cy  # (corner, pair), before z
        ahead = fwd[:, 0] * cx + fwd[:, 1] * cy
        side_z, ahead_z = normal[:, 2] * cz, fwd[:, 2] * cz
        lo = side.min(0) + side_z.min(0)
        hi = side.max(0) + side_z.max(0)
        return (lo <= 0) & (hi >= 0) & (ahead.max(0) + ahead_z.max(0) >= 0)

    def _nearest_box(self, r6, pair, x, y, z0, cos, sin, lab) -> np.ndarray:
        """The nearest box-part hit (inf: none) of rays r6 (6, P) with objects of one label,
        each ray in its pair's object frame (slab test, as float64)."""
        c, s = cos.take(pair), sin.take(pair)
        px, py, pz = r6[0] - x.take(pair), r6[1] - y.take(pair), r6[2] - z0.take(pair)
        o = (c * px + s * py, c * py - s * px, pz)
        with np.errstate(divide="ignore", invalid="ignore"):  # slabs; axis-parallel rays
            inv = (1.0 / (c * r6[3] + s * r6[4]), 1.0 / (c * r6[4] - s * r6[3]), 1.0 / r6[5])
            best = None
            for part in range(2):
                if not self._part_ok[part, lab]:
                    continue
                tn = tf = None
                for axis in range(3):
                    t1 = (self._bounds[axis, part, 0, lab] - o[axis]) * inv[axis]
                    t2 = (self._bounds[axis, part, 1, lab] - o[axis]) * inv[axis]
                    near, far = np.fmin(t1, t2), np.fmax(t1, t2)
                    tn = near if tn is None else np.maximum(tn, near)
                    tf = far if tf is None else np.minimum(tf, far)
                hit = np.where((tn <= tf) & (tn > 0), tn, np.inf)
                best = hit if best is None else np.minimum(best, hit)
        return best
