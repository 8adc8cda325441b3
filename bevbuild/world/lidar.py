"""A spinning semantic LiDAR ray-cast with Open3D's `RaycastingScene`.

The sensor fires `channels` beams spread evenly over the vertical field of view, at
`azimuth_steps` columns per revolution, clockwise from straight behind (the seam is behind
the vehicle, as on a roof-mounted spinning sensor). Column k fires at t = k / (steps · rate)
into the sweep, from where the sensor is at that instant (its pose interpolated between this
sweep's and the next one's), so the scan has real rolling-shutter motion.

Moving objects are placed where they are during the sweep: the sweep is split into
`SECTORS` azimuth sectors and each object is posed at the middle time of each sector that
can see it (a position error of at most v·T/(2·SECTORS), 4 cm at 14 m/s and 10 Hz). All sector
copies share one small scene, each lifted by its own large height offset; a ray is lifted
with its sector, so it can only reach its own copies within the sensor range.

Points are written in the sensor frame of the sweep's pose (motion compensated: the
world point is exact for that pose) unless `motion_compensated` is off, in which case each
point is in the sensor frame at its own firing time, as a raw sensor reports it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .scene import Mesh

SECTORS = 16
MIN_RANGE_M = 0.5


@dataclass
class Sweep:
    xyz: np.ndarray  # (N, 3) float32, sensor frame
    t: np.ndarray  # (N,) float32, seconds since the sweep started
    label: np.ndarray  # (N,) uint16
    instance: np.ndarray  # (N,) uint32


@dataclass
class DynamicObjects:
    """Moving objects at S instants: (S, K) world poses, and per object its label, instance,
    ground-plane bounding radius and height."""

    label: np.ndarray  # (K,) uint16
    instance: np.ndarray  # (K,) uint32
    radius: np.ndarray  # (K,)
    height: np.ndarray  # (K,)
    x: np.ndarray  # (S, K)
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray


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
        out = self.scene.cast_rays(self.o3d.core.Tensor(rays), nthreads=0)
        return out["t_hit"].numpy(), out["primitive_ids"].numpy()


def _pose_from(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = position
    return m


class Lidar:
    def __init__(self, sensor, templates: dict[int, tuple[np.ndarray, np.ndarray]]):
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
        self.period = 1.0 / sensor.rate_hz
        self.column_time = np.arange(steps) / steps * self.period
        self.ray_time = np.repeat(self.column_time, ch).astype(np.float32)
        self.lift = 2.0 * sensor.max_range_m + 200.0  # height offset between sector copies
        sector = np.arange(steps) * SECTORS // steps
        width = int(np.bincount(sector, minlength=SECTORS).max())
        self._sector_cols = np.full((SECTORS, width), -1, np.int64)
        for j in range(SECTORS):
            cols = np.flatnonzero(sector == j)
            self._sector_cols[j, : len(cols)] = cols
        first = np.maximum(self._sector_cols[:, :1], 0)[:, 0]
        count = (self._sector_cols >= 0).sum(1)
        self._sector_mid = first + np.maximum(count - 1, 0) // 2
        self._tan_el = np.tan(elevation)
        self.templates = templates

    def column_poses(self, pose0: np.ndarray, pose1: np.ndarray):
        """Sensor position (steps, 3) and rotation (steps, 3, 3) at each column's firing time."""
        alpha = self.column_time / self.period
        p = pose0[:3, 3][None] + alpha[:, None] * (pose1[:3, 3] - pose0[:3, 3])[None]
        rel = Rotation.from_matrix(pose0[:3, :3].T @ pose1[:3, :3]).as_rotvec()
        r = pose0[:3, :3][None] @ Rotation.from_rotvec(alpha[:, None] * rel[None]).as_matrix()
        return p, r

    def scan(
        self,
        static: StaticScene,
        pose0: np.ndarray,
        pose1: np.ndarray,
        objects_at,
        rng: np.random.Generator,
    ) -> Sweep:
        """One sweep from pose0 (this sweep's start) towards pose1 (the next sweep's start).

        `objects_at(times)` gives the DynamicObjects at those times (s) into the sweep.
        """
        sensor = self.sensor
        steps, ch = sensor.azimuth_steps, sensor.channels
        origin, rot = self.column_poses(pose0, pose1)
        rays = np.empty((steps, ch, 6), np.float32)
        rays[..., :3] = origin[:, None, :]
        rays[..., 3:] = self.dirs @ rot.transpose(0, 2, 1).astype(np.float32)
        rays = rays.reshape(-1, 6)
        t_hit, prim = static.cast(rays)
        hit = t_hit < sensor.max_range_m
        label = np.zeros(len(rays), np.uint16)
        instance = np.zeros(len(rays), np.uint32)
        label[hit] = static.mesh.label[prim[hit]]
        instance[hit] = static.mesh.instance[prim[hit]]
        self._cast_dynamic(rays, origin, rot, objects_at, t_hit, label, instance)

        keep = (t_hit < sensor.max_range_m) & (t_hit > MIN_RANGE_M)
        if sensor.dropout > 0:
            keep &= rng.random(len(rays), dtype=np.float32) >= sensor.dropout
        idx = np.flatnonzero(keep)
        r = t_hit[idx]
        if sensor.range_noise_m > 0:
            r = r + np.float32(sensor.range_noise_m) * rng.standard_normal(len(idx), np.float32)
        if sensor.motion_compensated:
            # each column's ray, expressed in the sensor frame of pose0
            rel = pose0[:3, :3].T @ rot  # (steps, 3, 3)
            offset = ((origin - pose0[:3, 3]) @ pose0[:3, :3]).astype(np.float32)
            dirs = (self.dirs @ rel.transpose(0, 2, 1).astype(np.float32)).reshape(-1, 3)
            col = idx // ch
            xyz = offset[col] + dirs[idx] * r[:, None]
        else:
            xyz = self.dirs.reshape(-1, 3)[idx] * r[:, None]
        return Sweep(xyz=xyz, t=self.ray_time[idx], label=label[idx], instance=instance[idx])

    def _cast_dynamic(self, rays, origin, rot, objects_at, t_hit, label, instance) -> None:
        """Cast the rays that can meet a moving object into one scene of per-sector copies.

        Per sector, an object is posed at the sector's middle time; the rays cast are those
        of its columns within the object's azimuth extent and of beams within its elevation
        extent, as seen from the sensor at that time.
        """
        sensor = self.sensor
        ch = sensor.channels
        sector_cols = self._sector_cols  # (S, C) column indices, -1 padding
        mids = self._sector_mid
        obj = objects_at(self.column_time[mids])
        if obj is None or not len(obj.label):
            return
        p = origin[mids]  # (S, 3)
        dx, dy = obj.x - p[:, :1], obj.y - p[:, 1:2]
        dist = np.hypot(dx, dy)
        r = obj.radius[None]
        near = dist < sensor.max_range_m + r
        if not near.any():
            return
        yaw_s = np.arctan2(rot[mids, 1, 0], rot[mids, 0, 0])
        az = np.arctan2(dy, dx) - yaw_s[:, None]
        half = np.arcsin(np.clip((r + 0.5) / np.maximum(dist, 1e-3), 0, 1))
        half = np.where(dist <= r + 0.5, np.pi, half)
        col_az = self.azimuth[np.maximum(sector_cols, 0)]  # (S, C)
        diff = np.abs((col_az[:, None, :] - az[:, :, None] + np.pi) % (2 * np.pi) - np.pi)
        seen = (diff <= half[:, :, None]) & near[:, :, None] & (sector_cols >= 0)[:, None, :]
        vis = seen.any(2)  # (S, K)
        if not vis.any():
            return
        # elevation band of each object: tan(elevation) from its bottom to its top
        close = np.maximum(dist - r, 0.5)
        lo = (obj.z - 0.3 - p[:, 2:3]) / close
        top = obj.z + obj.height[None] + 0.3 - p[:, 2:3]
        hi = np.where(top > 0, top / close, top / (dist + r))
        big = np.float64(1e9)
        col_lo = np.where(seen, lo[:, :, None], big).min(1)  # (S, C)
        col_hi = np.where(seen, hi[:, :, None], -big).max(1)
        ray_ok = (self._tan_el[None, None] >= col_lo[..., None]) & (
            self._tan_el[None, None] <= col_hi[..., None]
        )  # (S, C, ch)
        si, ci, bi = np.nonzero(ray_ok)
        if not len(si):
            return
        ray_idx = sector_cols[si, ci] * ch + bi
        # the posed copies of every visible (sector, object)
        s_idx, k_idx = np.nonzero(vis)
        parts_v, parts_t, parts_l, parts_i = [], [], [], []
        nv = 0
        for lab in np.unique(obj.label[k_idx]):
            m = obj.label[k_idx] == lab
            ss, kk = s_idx[m], k_idx[m]
            tv, tt = self.templates[int(lab)]
            c, s = np.cos(obj.yaw[ss, kk])[:, None], np.sin(obj.yaw[ss, kk])[:, None]
            vx = obj.x[ss, kk][:, None] + c * tv[:, 0] - s * tv[:, 1]
            vy = obj.y[ss, kk][:, None] + s * tv[:, 0] + c * tv[:, 1]
            vz = (obj.z[ss, kk] + self.lift * (ss + 1))[:, None] + tv[:, 2]
            parts_v.append(np.stack([vx, vy, vz], -1).reshape(-1, 3))
            n = len(ss)
            parts_t.append((tt[None] + (nv + len(tv) * np.arange(n))[:, None, None]).reshape(-1, 3))
            parts_l.append(np.full(n * len(tt), lab, np.uint16))
            parts_i.append(np.repeat(obj.instance[kk], len(tt)))
            nv += n * len(tv)
        o3d = self._o3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.concatenate(parts_v).astype(np.float32)),
            o3d.core.Tensor(np.concatenate(parts_t).astype(np.uint32)),
        )
        sub = rays[ray_idx]
        sub[:, 2] += (self.lift * (si + 1)).astype(np.float32)
        out = scene.cast_rays(o3d.core.Tensor(sub), nthreads=0)
        t_dyn = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        better = t_dyn < np.minimum(t_hit[ray_idx], sensor.max_range_m)
        win = ray_idx[better]
        t_hit[win] = t_dyn[better]
        label[win] = np.concatenate(parts_l)[prim[better]]
        instance[win] = np.concatenate(parts_i)[prim[better]]

    def _o3d(self):
        from ..open3d_loader import open3d

        return open3d()
