"""Ground removal for registration: by label where the taxonomy says what is ground
(`registration_mask`, which gives back the far ground once the map holds some), else
geometric.

Patchwork++ (Lee et al., RA-L 2022; PyPI `pypatchworkpp`) fits the ground zone by zone on a
concentric polar grid around the sensor, so it follows slopes and kerbs, where the plane
z = -mount_height of `non_ground` lets a rising road through. It runs on points in
the sensor frame with the sensor's height above the ground; each sweep is handled on its own.

Alone it can leave patches of a flat street's ground that come and go from sweep to sweep,
which KISS-ICP drifts on; so a point must also clear the sensor's ground plane by
`GROUND_CLEARANCE_M` (the plane alone lets a rising road through on sloping worlds).
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from ..taxonomy import rows_of

GROUND_CLEARANCE_M = 0.3  # points this much above the ground plane are "non-ground"
# Labelled ground that is registered too (docs/world.md, "Odometry on the world"): one point
# of it per GROUND_VOXEL_M cube of the sensor frame, few enough that its rings (which move
# with the sensor) do not outweigh the rest, enough to pin pitch and height.
GROUND_VOXEL_M = 2.0
# ... and only from this sweep on: until the map holds ground seen from several places, the
# ring pattern of the first sweep matches the next one best at zero motion (a car that starts
# at speed would be held there for good).
GROUND_AFTER_SWEEPS = 10
# ... and only where the sweep's ground is not an exact plane: a plane fit to it leaves more
# than this RMS (any real sensor's range noise does; a noise-free synthetic plane does not,
# and there the rings are all there is to match, which pulls towards standing still).
GROUND_MIN_RMS_M = 0.003


def non_ground(xyz: np.ndarray, mount_height: float) -> np.ndarray:
    """(N,) bool: points more than GROUND_CLEARANCE_M above the sensor's ground plane, the
    plane z = -mount_height of the sensor frame (the test for logs without semantics)."""
    return xyz[:, 2] > GROUND_CLEARANCE_M - mount_height


@contextlib.contextmanager
def _quiet_stdout():
    """Patchwork++'s constructor prints a line from C++ straight to file descriptor 1."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no descriptor 1 (a detached worker): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class PatchworkGround:
    """`mask(xyz)`: (N,) bool, True for the points Patchwork++ does not call ground and that
    lie above the sensor's ground plane by the clearance."""

    def __init__(self, mount_height: float, max_range: float):
        import pypatchworkpp

        params = pypatchworkpp.Parameters()
        self.mount_height = float(mount_height)
        params.sensor_height = float(mount_height)
        params.max_range = float(max_range)
        params.min_range = 0.5
        params.verbose = False
        params.enable_RNR = False  # reflected-noise removal needs intensities, which logs lack
        with _quiet_stdout():
            self._pw = pypatchworkpp.patchworkpp(params)

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        keep = np.zeros(len(xyz), bool)
        if len(xyz):
            self._pw.estimateGround(np.ascontiguousarray(xyz, dtype=np.float64))
            keep[np.asarray(self._pw.getNongroundIndices(), dtype=np.int64)] = True
            keep &= non_ground(xyz, self.mount_height)
        return keep


def ground_subsample(xyz: np.ndarray, voxel: float = GROUND_VOXEL_M) -> np.ndarray:
    """Indices (ascending) of the first point in each `voxel`-metre cube: deterministic."""
    if not len(xyz):
        return np.zeros(0, np.int64)
    # each axis's cube coordinate, contiguous, straight from its column (no (N, 3) temporaries)
    axes = [np.floor(xyz[:, k] / voxel) for k in range(3)]
    lo = [float(a.min()) for a in axes]
    span = [int(a.max() - low) + 1 for a, low in zip(axes, lo, strict=True)]
    cubes = span[0] * span[1] * span[2]
    if cubes <= 1 << 16:  # the sweep's cubes numbered densely
        key = axes[0] - lo[0]  # (exact integers in float32)
        key *= span[1]
        key += axes[1] - lo[1]
        key *= span[2]
        key += axes[2] - lo[2]
        # each cube's smallest index by a scatter (no sort of the points)
        first = np.full(cubes, len(xyz), np.intp)
        np.minimum.at(first, key.astype(np.intp), np.arange(len(xyz)))
        first = first[first < len(xyz)]
        first.sort()
        return first
    cell = np.stack(axes, axis=1).astype(np.int64) + (1 << 20)  # within +-1000 km: >= 0
    key = (cell[:, 0] << 42) | (cell[:, 1] << 21) | cell[:, 2]
    return np.sort(np.unique(key, return_index=True)[1])


def plane_rms(xyz: np.ndarray) -> float:
    """RMS height residual of the least-squares plane z = ax + by + c through `xyz`, by the
    normal equations of the centred points (the plane of a least-squares solve of the N x 3
    system, to rounding), and the residual from them too: zz - a xz - b yz at the solution
    (to rounding of a pass over the residuals)."""
    if len(xyz) < 4:
        return 0.0
    x, y, z = (xyz[:, k].astype(np.float64) for k in range(3))
    for v in (x, y, z):
        v -= v.mean()
    xx, xy, yy, xz, yz = np.dot(x, x), np.dot(x, y), np.dot(y, y), np.dot(x, z), np.dot(y, z)
    # (singular or not: a least-squares plane)
    a, b = np.linalg.lstsq(np.array([[xx, xy], [xy, yy]]), np.array([xz, yz]), rcond=None)[0]
    return float(np.sqrt(max(np.dot(z, z) - a * xz - b * yz, 0.0) / len(z)))


PLANE_SUBSET_STRIDE = 16  # plane_rms_above: every 16th point first


def plane_rms_above(xyz: np.ndarray, threshold: float) -> bool:
    """plane_rms(xyz) > threshold, the same answer, mostly from every PLANE_SUBSET_STRIDE-th
    point: the least-squares plane of a subset leaves it no more residual than any plane does,
    the full set's one included, so the full set's residual sum of squares is at least the
    subset's. Where the subset's alone is 4x the threshold's (an RMS over all the points
    of twice the threshold; far beyond any rounding of either), the full set is above it too;
    else (an exact plane, a close call, a handful of points) plane_rms decides."""
    sub = xyz[::PLANE_SUBSET_STRIDE]
    if len(sub) >= 4 and len(sub) < len(xyz):
        rss = plane_rms(sub) ** 2 * len(sub)
        if rss > 4.0 * threshold**2 * len(xyz):
            return True
    return plane_rms(xyz) > threshold


def registration_mask(tax, lookup: np.ndarray | None):
    """The points to register, sweep by sweep (call it once per sweep, in order): those not
    of a class that is a member of `ground` or `drivable` (by label, or for an
    open-vocabulary point by its most similar class h*), and after GROUND_AFTER_SWEEPS sweeps
    also a subsample of the ground (`ground_subsample`) where it is not an exact plane
    (`plane_rms` above GROUND_MIN_RMS_M). None (the
    geometric test) when the taxonomy has no such class."""
    ground = tax.membership("ground") | tax.membership("drivable")
    if not ground.any():
        return None
    table = tax.embedding_table.astype(np.float32)
    if lookup is not None:  # by label id: registered unless of a ground class (or no class)
        registered = (lookup < 0) | ~ground[np.maximum(lookup, 0)]
        # ... and for every uint16 id (ids past the lookup read its last entry, as `rows_of`):
        # one gather a sweep, not a clip and a gather
        by_id = registered[np.minimum(np.arange(1 << 16), len(registered) - 1)]
    sweeps = 0

    def select(frame) -> np.ndarray:
        nonlocal sweeps
        if lookup is None:
            keep = ~ground[(frame.embedding.astype(np.float32) @ table.T).argmax(axis=1)]
        elif frame.label.dtype == np.uint16:
            keep = by_id.take(frame.label)
        else:
            keep = rows_of(registered, frame.label)
        sweeps += 1
        if sweeps > GROUND_AFTER_SWEEPS:
            ground_points = np.flatnonzero(~keep)
            xyz = frame.xyz.take(ground_points, axis=0)  # (by index: faster than xyz[...])
            if plane_rms_above(xyz, GROUND_MIN_RMS_M):
                keep[ground_points[ground_subsample(xyz)]] = True
        return keep

    return select
