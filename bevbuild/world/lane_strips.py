"""Ribbons along a lane that follow the ground: surfaces (roads, sidewalks, markings), vertical
strips (curbs, hedges) and slabs with thickness (walls, fences, rails), and how finely a lane
is sampled.
"""

from __future__ import annotations

import math

import numpy as np

from .ground import Ground
from .lanes import lane_points, lane_radius
from .mesh import strip_triangles


def surface_strip(ground: Ground, lane, s, lat0, lat1, lift=0.0):
    """Ribbons on the ground between laterals lat0 and lat1 along a lane, s: (k, m)."""
    s = np.atleast_2d(s)
    k, m = s.shape
    xy0, _ = lane_points(lane, s, lat0)
    xy1, _ = lane_points(lane, s, lat1)
    xy = np.stack([xy0, xy1], 2)  # (k, m, 2, 2)
    z = ground.height(xy[..., 0], xy[..., 1]) + lift
    v = np.concatenate([xy, z[..., None]], -1).reshape(-1, 3)
    return v, strip_triangles(k, m)


def wall_strip(ground: Ground, lane, s, lat, z0, z1):
    """Vertical ribbons at lateral `lat` along a lane from ground+z0 to ground+z1, s: (k, m)."""
    s = np.atleast_2d(s)
    k, m = s.shape
    xy, _ = lane_points(lane, s, lat)
    g = ground.height(xy[..., 0], xy[..., 1])
    lo = np.concatenate([xy, (g + z0)[..., None]], -1)
    hi = np.concatenate([xy, (g + z1)[..., None]], -1)
    v = np.stack([lo, hi], 2).reshape(-1, 3)
    return v, strip_triangles(k, m)


def wall_slab(ground: Ground, lane, s, lat, z0, z1, thickness):
    """A run with thickness: both faces at lat ± thickness / 2, its top, and its two ends."""
    h = thickness / 2
    parts = [
        wall_strip(ground, lane, s, lat - h, z0, z1),
        wall_strip(ground, lane, s, lat + h, z0, z1),
        surface_strip(ground, lane, s, lat - h, lat + h, z1),
    ]
    s = np.atleast_2d(s)
    ends = np.concatenate([s[:, :1], s[:, :1], s[:, -1:], s[:, -1:]], 1)  # (k, 4): two per end
    xy0, _ = lane_points(lane, ends, lat - h)
    xy1, _ = lane_points(lane, ends, lat + h)
    g = ground.height(xy0[..., 0], xy0[..., 1])
    z = np.where(np.arange(4) % 2 == 0, z0, z1) + g
    quad = np.stack([xy0, xy1], 2)  # (k, 4, 2, 2): per end, bottom/top rows, two faces
    v = np.concatenate([quad, np.broadcast_to(z[..., None, None], (*z.shape, 2, 1))], -1)
    v = v.reshape(-1, 3)  # per strip: 8 vertices (end a bottom 0,1, top 2,3; end b 4..7)
    cap = np.array([[0, 1, 3], [0, 3, 2], [4, 5, 7], [4, 7, 6]])
    t = (cap[None] + 8 * np.arange(s.shape[0])[:, None, None]).reshape(-1, 3)
    parts.append((v, t))
    vs, ts, n = [], [], 0
    for pv, pt in parts:
        vs.append(pv)
        ts.append(pt + n)
        n += len(pv)
    return np.concatenate(vs), np.concatenate(ts)


def samples(s0: float, s1: float, step: float) -> np.ndarray:
    n = max(2, int(math.ceil((s1 - s0) / step)) + 1)
    return np.linspace(s0, s1, n)


def lane_step(lane) -> float:
    """Sampling step along a lane: finer on tight curves."""
    r = lane_radius(lane)
    return 2.0 if r > 200 else max(0.5, min(2.0, r / 12))
