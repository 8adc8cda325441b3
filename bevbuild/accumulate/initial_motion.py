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


def fitness(source: np.ndarray, pose: np.ndarray, tree, threshold: float) -> float:
    """The share of `source` (sensor frame) within `threshold` of the map (`tree`) at `pose`."""
    dist, _ = tree.query(source @ pose[:3, :3].T + pose[:3, 3], distance_upper_bound=threshold)
    return float(np.mean(dist < threshold))


def first_motion(icp, points: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """The motion from the sweep `icp` (a `kiss_icp.kiss_icp.KissICP`) has registered to the
    sweep of `points` (float64, the points to register) that fits its map best, from each of
    `guesses()`: to set as `icp.last_delta` before `icp.register_frame(points, timestamps)`."""
    from kiss_icp.registration import Registration
    from scipy.spatial import cKDTree

    coarse = Registration(ITERATIONS, icp.config.registration.convergence_criterion, 1)
    frame = icp.preprocessor.preprocess(points, timestamps, np.eye(4))
    source, _ = icp.voxelize(frame)  # the points KISS-ICP registers
    voxel = icp.config.mapping.voxel_size
    tree = cKDTree(icp.local_map.point_cloud())
    poses, fits = [], []
    for guess in guesses():
        pose = coarse.align_points_to_map(
            points=source,
            voxel_map=icp.local_map,
            initial_guess=icp.last_pose @ guess,
            max_correspondance_distance=3 * voxel,
            kernel=voxel,
        )
        poses.append(pose)
        fits.append(fitness(source, pose, tree, 0.5 * voxel))
    best = poses[int(np.argmax(fits))]  # a tie keeps the nearer guess
    if np.linalg.norm(best[:3, 3] - poses[0][:3, 3]) < SAME_M * voxel:
        return np.eye(4)  # where no motion leads there too, KISS-ICP starts as it always did
    return np.linalg.inv(icp.last_pose) @ best
