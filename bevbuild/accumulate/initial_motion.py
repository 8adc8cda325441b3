"""KISS-ICP's first motion: a small search instead of a guess of standing still.

KISS-ICP predicts each sweep's motion by the last one (constant velocity), and its first
prediction is no motion at all. An ego already at highway speed (2.5 m a sweep) on a road
lined with guard-rail posts every 2 m, with traffic moving along, lets that first
registration settle on a wrong step (0.5-0.7 m: the posts alias it, traffic agrees with
standing still); the prediction then carries the wrong speed on, and once the ground is
registered too (ground_removal.registration_mask) it falls to zero: about 100 % error.

So the second sweep is registered from several guesses, none and horizontal steps of 1, 2,
... MAX_STEP_M in 8 directions (a sensor need not face forward, nor an ego drive forward),
with KISS-ICP's own registration against its map of the first sweep; the pose that leaves the
largest share of the sweep within half a voxel of the map (after ITERATIONS steps from each)
is KISS-ICP's first motion guess, which its own registration of the sweep then refines;
where the guess of no motion reaches that pose too (within a tenth of a voxel), KISS-ICP keeps
its own first guess, so a log it already started right on gives the same poses as before. No
ground truth, the same result on every run (one thread, a fixed list of guesses), once per
sequence (0.3-0.7 s CPU on 32 and 64 x 1024 sweeps, nearly all its 49 coarse registrations).
"""

from __future__ import annotations

import numpy as np

MAX_STEP_M = 6.0  # per sweep: 60 m/s at 10 Hz
STEP_M = 1.0  # between guesses in a direction: well within one registration's reach
DIRECTIONS = 8
ITERATIONS = 10  # a coarse registration from each guess; KISS-ICP refines the best one
SAME_M = 0.1  # of a voxel: the best guess's pose is the no-motion guess's


def guesses(
    max_step: float = MAX_STEP_M, step: float = STEP_M, directions: int = DIRECTIONS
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


class NearPoints:
    """`near(query)`: (M,) bool, whether a point of `points` is closer than `radius` to each
    query point: scipy's cKDTree's answers (test_initial_motion) without scipy's import (0.3 s
    a process). The points are kept in cubes of twice the radius, so the ball around a query
    point lies within the 2 x 2 x 2 cubes nearest to it; the cubes are numbered densely (the
    map: 2 max_range / voxel = 200 across, one int32 each)."""

    def __init__(self, points: np.ndarray, radius: float):
        self.radius = float(radius)
        cube = np.floor(points / (2 * self.radius)).astype(np.int64)
        self.lo = cube.min(axis=0) - 2  # two empty cubes on each side
        self.shape = cube.max(axis=0) - self.lo + 3
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        key = (cube - self.lo) @ self.strides
        order = np.argsort(key, kind="stable")
        self.points = points[order]
        keys, self.starts, self.counts = np.unique(
            key[order], return_index=True, return_counts=True
        )
        self.slot = np.full(int(np.prod(self.shape)), -1, np.int32)  # of a cube in `keys`
        self.slot[keys] = np.arange(len(keys))

    def near(self, query: np.ndarray) -> np.ndarray:
        scaled = query / (2 * self.radius)
        cube = np.floor(scaled)
        # towards the nearer neighbouring cube along each axis
        step = np.where(scaled - cube < 0.5, -self.strides, self.strides)
        cube = cube.astype(np.int64) - self.lo
        # (a query point in the outer empty cube or beyond is a cube or more from every point)
        inside = np.flatnonzero(np.all((cube >= 1) & (cube < self.shape - 1), axis=1))
        key, step = (cube[inside] @ self.strides)[:, None], step[inside]
        for axis in range(3):  # the 2, 4, then 8 cubes nearest
            key = np.concatenate([key, key + step[:, axis, None]], axis=1)
        slot = self.slot[key.ravel()]
        found = slot >= 0
        owner, slot = np.repeat(inside, 8)[found], slot[found]
        counts = self.counts[slot]
        pair_owner = np.repeat(owner, counts)  # each query point with each point of its cubes
        offset = np.arange(len(pair_owner)) - np.repeat(np.cumsum(counts) - counts, counts)
        diff = query[pair_owner] - self.points[np.repeat(self.starts[slot], counts) + offset]
        out = np.zeros(len(query), bool)
        out[pair_owner[np.einsum("ij,ij->i", diff, diff) < self.radius**2]] = True
        return out


def fitness(source: np.ndarray, pose: np.ndarray, near: NearPoints) -> float:
    """The share of `source` (sensor frame) near the map (`near`) at `pose`."""
    return float(np.mean(near.near(source @ pose[:3, :3].T + pose[:3, 3])))


def first_motion(icp, points, timestamps: list) -> np.ndarray:
    """The motion from the sweep `icp` (a `kiss_icp.kiss_icp.KissICP`) has registered to the
    sweep of `points` (KISS-ICP's point vector of the points to register), that fits its map
    best, from each of `guesses()`: to set as `icp.last_delta` before registering the sweep."""
    from kiss_icp.pybind.kiss_icp_pybind import _Registration, _voxel_down_sample

    voxel = icp.config.mapping.voxel_size
    coarse = _Registration(ITERATIONS, icp.config.registration.convergence_criterion, 1)
    frame = icp.preprocessor._preprocessor._preprocess(points, timestamps, np.eye(4))
    source = _voxel_down_sample(_voxel_down_sample(frame, voxel * 0.5), voxel * 1.5)
    near = NearPoints(icp.local_map.point_cloud(), 0.5 * voxel)
    poses, fits = [], []
    for guess in guesses():
        pose = coarse._align_points_to_map(
            source, icp.local_map._internal_map, icp.last_pose @ guess, 3 * voxel, voxel
        )
        poses.append(pose)
        fits.append(fitness(np.asarray(source), pose, near))
    best = poses[int(np.argmax(fits))]  # a tie keeps the nearer guess
    if np.linalg.norm(best[:3, 3] - poses[0][:3, 3]) < SAME_M * voxel:
        return np.eye(4)  # where no motion leads there too, KISS-ICP starts as it always did
    return np.linalg.inv(icp.last_pose) @ best
