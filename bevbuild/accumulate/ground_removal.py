"""Geometric ground removal for registration, where labels do not say what is ground.

Patchwork++ (Lee et al., RA-L 2022; PyPI `pypatchworkpp`) fits the ground zone by zone on a
concentric polar grid around the sensor, so it follows slopes and kerbs, where the plane
z = -mount_height of `odometry.non_ground` lets a rising road through. It runs on points in
the sensor frame with the sensor's height above the ground; each sweep is handled on its own.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np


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
    """`mask(xyz)`: (N,) bool, True for the points Patchwork++ does not call ground."""

    def __init__(self, mount_height: float, max_range: float):
        import pypatchworkpp

        params = pypatchworkpp.Parameters()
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
        return keep
