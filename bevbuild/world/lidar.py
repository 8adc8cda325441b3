"""A spinning semantic LiDAR ray-cast with Open3D's `RaycastingScene`.

The sensor fires `channels` beams spread evenly over the vertical field of view, at
`azimuth_steps` columns per revolution, clockwise from straight behind (the seam is behind
the vehicle, as on a roof-mounted spinning sensor). Column k fires at t = k / (steps · rate)
into the sweep, from where the sensor is at that instant (its pose interpolated between this
sweep's and the next one's), so the scan has real rolling-shutter motion.

Moving objects (vehicles, pedestrians) are boxes intersected analytically, each posed where
it is at the instant the ray fires (linearly between its poses at the sweep's start and
end); only rays within an object's azimuth and elevation extent are tested.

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
        # nthreads=0: Open3D's default, all cores
        out = self.scene.cast_rays(self.o3d.core.Tensor(rays), nthreads=0)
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
        self._tan_el = np.tan(elevation)
        # per label: the boxes of its body, its bounding radius and height
        self._radius = np.zeros(256)
        self._height = np.zeros(256)
        self._bounds = np.zeros((3, 2, 2, 256))  # axis, part, (low, high), label
        self._part_ok = np.zeros((2, 256), bool)
        for lab, (length, width, height) in SIZE.items():
            cx, cy, z0, z1, pl, pw = body_parts(lab).T
            self._bounds[0, :, :, lab] = np.stack([cx - pl / 2, cx + pl / 2], 1)
            self._bounds[1, :, :, lab] = np.stack([cy - pw / 2, cy + pw / 2], 1)
            self._bounds[2, :, :, lab] = np.stack([z0, z1], 1)
            self._part_ok[:, lab] = pl > 0
            self._radius[lab] = math.hypot(length, width) / 2 + 0.2
            self._height[lab] = height

    def column_poses(self, pose0: np.ndarray, pose1: np.ndarray):
        """Sensor position (steps, 3) and rotation (steps, 3, 3) at each column's firing time."""
        alpha = self.column_time / self.period
        p = pose0[:3, 3][None] + alpha[:, None] * (pose1[:3, 3] - pose0[:3, 3])[None]
        rel = Rotation.from_matrix(pose0[:3, :3].T @ pose1[:3, :3]).as_rotvec()
        r = pose0[:3, :3][None] @ Rotation.from_rotvec(alpha[:, None] * rel[None]).as_matrix()
        return p, r

    def rays(self, pose0: np.ndarray, pose1: np.ndarray):
        """A sweep's (steps * channels, 6) float32 rays (origin, direction) in firing order,
        and the sensor position and rotation at each column's firing time (`column_poses`)."""
        steps, ch = self.sensor.azimuth_steps, self.sensor.channels
        origin, rot = self.column_poses(pose0, pose1)
        rays = np.empty((steps, ch, 6), np.float32)
        np.matmul(self.dirs, rot.transpose(0, 2, 1).astype(np.float32), out=rays[..., 3:])
        rays[..., :3] = origin.astype(np.float32)[:, None, :]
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
        sensor = self.sensor
        rays, origin, rot = self.rays(pose0, pose1)
        t_hit, prim = static.cast(rays)
        # misses carry an invalid primitive id: clipped here, dropped below with their range
        label = static.mesh.label.take(prim, mode="clip")
        instance = static.mesh.instance.take(prim, mode="clip")
        self._hit_moving(rays, origin, rot, objects, t_hit, label, instance)

        keep = (t_hit < sensor.max_range_m) & (t_hit > MIN_RANGE_M)
        if sensor.dropout > 0:
            keep &= rng.random(len(rays), dtype=np.float32) >= sensor.dropout
        idx = np.flatnonzero(keep)
        r = t_hit.take(idx)
        if sensor.range_noise_m > 0:
            r += np.float32(sensor.range_noise_m) * rng.standard_normal(len(idx), np.float32)
        # coordinates as (3, n) rows: numpy is slow on many short (n, 3) rows
        if sensor.motion_compensated:
            kept = rays.T.take(idx, axis=1)  # (6, n)
            world = kept[3:] * r
            world += kept[:3]
            world -= pose0[:3, 3:4].astype(np.float32)
            xyz = pose0[:3, :3].T.astype(np.float32) @ world
        else:
            xyz = self._dirs_t.take(idx, axis=1) * r
        return Sweep(
            xyz=np.ascontiguousarray(xyz.T),
            t=self.ray_time.take(idx),
            label=label.take(idx),
            instance=instance.take(idx),
        )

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

    def _hit_moving(self, rays, origin, rot, objects, t_hit, label, instance) -> None:
        """Intersect the rays with the moving objects' boxes, each posed exactly where it is
        when the ray fires. Only rays within an object's azimuth and elevation extent (as
        seen from the sensor at that instant) are tested."""
        if objects is None or not len(objects.label):
            return
        sensor = self.sensor
        ch = sensor.channels
        # objects that can come within range during the sweep (they move < 5 m in it)
        d0 = np.hypot(objects.x[0] - origin[0, 0], objects.y[0] - origin[0, 1])
        reach = sensor.max_range_m + self._radius[objects.label] + 5.0
        if not (d0 < reach).all():
            objects = objects.subset(d0 < reach)
            if not len(objects.label):
                return
        a = self.column_time / self.period  # (steps,) fraction of the sweep
        kk, cc = self._candidate_columns(objects, origin, rot)
        if not len(kk):
            return
        # each candidate (object, column): the object where it is when the column fires
        x = objects.x[0][kk] + a[cc] * (objects.x[1] - objects.x[0])[kk]
        y = objects.y[0][kk] + a[cc] * (objects.y[1] - objects.y[0])[kk]
        d = np.hypot(x - origin[cc, 0], y - origin[cc, 1])
        r = self._radius[objects.label[kk]]
        near = d < sensor.max_range_m + r
        kk, cc, x, y, d, r = kk[near], cc[near], x[near], y[near], d[near], r[near]
        # beams that can meet the object: its elevation band from this column's origin
        z0 = objects.z[0][kk] + a[cc] * (objects.z[1] - objects.z[0])[kk]
        close = np.maximum(d - r, 0.3)
        lo = (z0 - 0.2 - origin[cc, 2]) / close
        top = z0 + self._height[objects.label[kk]] + 0.2 - origin[cc, 2]
        hi = np.where(top > 0, top / close, top / (d + r))
        b0 = np.searchsorted(self._tan_el, lo, "left")
        n = np.searchsorted(self._tan_el, hi, "right") - b0
        n = np.maximum(n, 0)
        total = int(n.sum())
        if not total:
            return
        pair = np.repeat(np.arange(len(kk)), n)
        first = np.cumsum(n) - n
        beam = b0[pair] + (np.arange(total) - first[pair])
        k, c = kk[pair], cc[pair]
        ray = c * ch + beam
        # each ray in its object's frame, at the ray's firing time
        dyaw = (objects.yaw[1] - objects.yaw[0] + np.pi) % (2 * np.pi) - np.pi
        yaw = objects.yaw[0][k] + a[c] * dyaw[k]
        cos, sin = np.cos(yaw), np.sin(yaw)
        r6 = np.take(rays, ray, axis=0).astype(np.float64).T  # (6, P): long rows, fast
        px, py, pz = r6[0] - x[pair], r6[1] - y[pair], r6[2] - z0[pair]
        o = np.stack([cos * px + sin * py, cos * py - sin * px, pz])  # (axis, P)
        u = np.stack([cos * r6[3] + sin * r6[4], cos * r6[4] - sin * r6[3], r6[5]])
        labels = objects.label[k]
        bounds = self._bounds.take(labels, axis=3)  # (axis, part, low/high, P)
        with np.errstate(divide="ignore", invalid="ignore"):  # slabs; axis-parallel rays
            inv = 1.0 / u
            t1 = (bounds[:, :, 0] - o[:, None]) * inv[:, None]
            t2 = (bounds[:, :, 1] - o[:, None]) * inv[:, None]
            tn = np.fmin(t1, t2).max(0)  # (part, P)
            tf = np.fmax(t1, t2).min(0)
        hit = (tn <= tf) & (tn > 0) & self._part_ok.take(labels, axis=1)
        best = np.where(hit, tn, np.inf).min(0)
        better = best < np.minimum(t_hit.take(ray), sensor.max_range_m)
        if not better.any():
            return
        ray, best, k = ray[better], best[better], k[better]
        order = np.lexsort((best, ray))  # nearest object per ray first
        ray, best, k = ray[order], best[order], k[order]
        first_of_ray = np.concatenate([[True], ray[1:] != ray[:-1]])
        ray, best, k = ray[first_of_ray], best[first_of_ray], k[first_of_ray]
        t_hit[ray] = best
        label[ray] = objects.label[k]
        instance[ray] = objects.instance[k]
