"""The ground height model: gently rolling terrain, so sloping roads are part of every world.

z(x, y) is a sum of three long plane waves with random directions and phases. Each wave's
amplitude is set from its wavelength so that its steepest grade is fixed; the grades add up
to at most `max_grade` (5 %: a steep urban street, a normal highway grade).
"""

from __future__ import annotations

import numpy as np

WAVELENGTHS_M = (520.0, 310.0, 190.0)
GRADE_SHARE = (0.5, 0.3, 0.2)


class Ground:
    """Smooth terrain height z(x, y) and its gradient, both vectorised."""

    def __init__(self, seed: int, max_grade: float = 0.05):
        rng = np.random.default_rng([seed, 0x67])
        angles = rng.uniform(0, 2 * np.pi, len(WAVELENGTHS_M))
        self.k = (
            np.stack([np.cos(angles), np.sin(angles)], 1)
            * (2 * np.pi / np.asarray(WAVELENGTHS_M))[:, None]
        )  # (3, 2) wave vectors
        self.phase = rng.uniform(0, 2 * np.pi, len(WAVELENGTHS_M))
        grades = max_grade * np.asarray(GRADE_SHARE)
        self.amplitude = grades / np.linalg.norm(self.k, axis=1)

    def height(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase
        return (self.amplitude * np.sin(arg)).sum(-1)

    def footing(self, x, y, radius) -> np.ndarray:
        """The height an object of `radius` stands at: its centre's (at 5 % at most, the
        0.1-0.6 m an object's base reaches below the ground covers its downhill side)."""
        return self.height(x, y)

    def rough(self, x, y, margin=0.0) -> np.ndarray:
        """Whether the land at (x, y) is not smooth (within `margin`): never here, the
        rolling ground is (`Embankments` has slopes)."""
        return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape, dtype=bool)

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase
        c = self.amplitude * np.cos(arg)
        return (c * self.k[:, 0]).sum(-1), (c * self.k[:, 1]).sum(-1)

    def frame(self, x, y, yaw) -> np.ndarray:
        """(…, 3, 3) rotations of a vehicle at (x, y) heading `yaw`, resting on the ground.

        Columns are the vehicle's forward, left and up axes in the world: the forward axis
        follows the slope along the heading, up is the ground normal.
        """
        gx, gy = self.gradient(x, y)
        yaw = np.asarray(yaw, dtype=np.float64)
        up = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        up /= np.linalg.norm(up, axis=-1, keepdims=True)
        heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
        left = np.cross(up, heading)
        left /= np.linalg.norm(left, axis=-1, keepdims=True)
        forward = np.cross(left, up)
        return np.stack([forward, left, up], -1)
