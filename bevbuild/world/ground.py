"""The land's height: gently rolling ground everywhere, so sloping roads are part of every
world, and beside a highway the embankments.

`Ground`: z(x, y) is a sum of three long plane waves with random directions and phases. Each
wave's amplitude is set from its wavelength so that its steepest grade is fixed; the grades
add up to at most `max_grade` (5 %: a steep urban street, a normal highway grade).

`Embankments`: the land beside a highway is not level with it. Beyond a level verge the ground
falls away in a fill slope (the road on an embankment) or rises in a cut slope (the road in a
cutting), 1:2 to 1:3, to as much as 4 m below or above the road, in stretches of a few hundred
metres with level stretches between; under an overpass the highway is in a cutting.

`Embankments` is a ground model for what is built beside the roads (`height`, `footing`,
`rough`, as `Ground` has): the rolling `Ground` plus an offset that is zero on the roads and on
the verge, so the roads (built on the plain ground), the kerbs, rails and posts on the verge,
and the vehicles driving there (on the plain ground) all agree with it. The offset is a
function of the distance to the nearest road (a distance transform of the road raster,
interpolated bilinearly) and of a smooth signed height field H (three long plane waves, as the
ground is made): sign(H) · ramp((d - VERGE_M) / run, |H|), a ramp from 0 to |H| whose knees
(the slope's top and toe) are rounded. Deterministic for a random stream.
"""

from __future__ import annotations

import numpy as np

WAVELENGTHS_M = (520.0, 310.0, 190.0)
GRADE_SHARE = (0.5, 0.3, 0.2)

VERGE_M = 4.0  # level land beyond the road edge: the kerb, rails, delineators, signs, lights
MAX_HEIGHT_M = 4.0  # of a cut or fill, above or below the road
SLOPE_RUN = (2.0, 3.0)  # horizontal metres per metre of height (1:2 to 1:3), one per world
KNEE_M = 0.8  # the top and toe are rounded over ±KNEE_M of height (± KNEE_M · run metres)
EMBANKMENT_WAVELENGTHS_M = (900.0, 560.0, 350.0)  # of the height field: stretches of ~100-400 m
WAVE_SHARE = (0.5, 0.3, 0.2)
LEVEL_BELOW = 0.15  # |field| below this: a level stretch
FULL_ABOVE = 0.6  # |field| above this: MAX_HEIGHT_M
OVERPASS_CUT_M = (60.0, 200.0)  # a full cut within 60 m of an overpass, none beyond 200 m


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


class Embankments:
    """Ground height beside the roads of a highway world: `Ground` plus cuts and fills."""

    def __init__(
        self,
        ground: Ground,
        road: np.ndarray,
        origin: tuple[float, float],
        resolution: float,
        rng: np.random.Generator,
        overpasses=(),
    ):
        """`road`: (H, W) bool raster of the roads alone, cell (i, j) covering
        [x0 + j·res, x0 + (j+1)·res) × [y0 + i·res, …); `overpasses`: (K, 2) positions."""
        from scipy.ndimage import distance_transform_edt, gaussian_filter

        self.ground = ground
        self.x0, self.y0 = origin
        self.res = resolution
        # smoothed over a cell: the raster's staircase edges would ripple the slopes
        distance = gaussian_filter(distance_transform_edt(~road), 1.0) * resolution
        self.distance = distance.astype(np.float32)
        angles = rng.uniform(0, 2 * np.pi, len(EMBANKMENT_WAVELENGTHS_M))
        self.k = (
            np.stack([np.cos(angles), np.sin(angles)], 1)
            * (2 * np.pi / np.asarray(EMBANKMENT_WAVELENGTHS_M))[:, None]
        )
        self.phase = rng.uniform(0, 2 * np.pi, len(EMBANKMENT_WAVELENGTHS_M))
        self.run = float(rng.uniform(*SLOPE_RUN))
        self.overpasses = np.asarray(overpasses, dtype=np.float64).reshape(-1, 2)

    def road_distance(self, x, y) -> np.ndarray:
        """Distance (m) to the nearest road: bilinear between the raster's cell centres (the
        outermost road cells, those the road's edge crosses, centre on it on average)."""
        fx = (np.asarray(x, dtype=np.float64) - self.x0) / self.res - 0.5
        fy = (np.asarray(y, dtype=np.float64) - self.y0) / self.res - 0.5
        h, w = self.distance.shape
        fx, fy = np.clip(fx, 0, w - 1), np.clip(fy, 0, h - 1)
        j, i = np.minimum(fx.astype(np.int64), w - 2), np.minimum(fy.astype(np.int64), h - 2)
        tx, ty = fx - j, fy - i
        d = self.distance
        top = d[i, j] * (1 - tx) + d[i, j + 1] * tx
        bottom = d[i + 1, j] * (1 - tx) + d[i + 1, j + 1] * tx
        return top * (1 - ty) + bottom * ty

    def stretch_height(self, x, y) -> np.ndarray:
        """Signed height H of the cut (> 0: land above the road) or fill (< 0) at (x, y)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase
        field = (np.asarray(WAVE_SHARE) * np.sin(arg)).sum(-1)
        size = _smoothstep((np.abs(field) - LEVEL_BELOW) / (FULL_ABOVE - LEVEL_BELOW))
        h = np.sign(field) * MAX_HEIGHT_M * size
        if len(self.overpasses):
            near = np.linalg.norm(
                np.stack([x, y], -1)[..., None, :] - self.overpasses, axis=-1
            ).min(-1)
            r0, r1 = OVERPASS_CUT_M
            w = _smoothstep((r1 - near) / (r1 - r0))  # blends whatever is there into a cut
            h = h + w * (MAX_HEIGHT_M - h)
        return h

    def offset(self, x, y) -> np.ndarray:
        """Height of the land above the plain ground: 0 within VERGE_M - KNEE_M · run of a
        road, then the slope, then |H| (m)."""
        h = self.stretch_height(x, y)
        u = (self.road_distance(x, y) - VERGE_M) / self.run
        top = np.abs(h)
        return np.sign(h) * (_knee(u) - _knee(u - top))

    def rough(self, x, y, margin=0.0) -> np.ndarray:
        """Whether (x, y) is within `margin` (m) of a slope or its knees: elsewhere the land
        is the ground itself (roads, verges, level stretches) or the ground plus a slowly
        varying H (beyond the toe or the top), smooth."""
        top = np.abs(self.stretch_height(x, y))
        d = self.road_distance(x, y)
        start = VERGE_M - KNEE_M * self.run
        end = VERGE_M + (top + KNEE_M) * self.run
        return (top > 0) & (d > start - margin) & (d < end + margin)

    def height(self, x, y) -> np.ndarray:
        return self.ground.height(x, y) + self.offset(x, y)

    def footing(self, x, y, radius) -> np.ndarray:
        """The height an object of `radius` stands at: the lowest land under it (on a slope
        its downhill side would float)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        r = np.asarray(radius, dtype=np.float64)[..., None]
        ring = self.height(x[..., None] + r * np.cos(a), y[..., None] + r * np.sin(a))
        return np.minimum(self.height(x, y), ring.min(-1))


def _smoothstep(t) -> np.ndarray:
    """0 below 0, 1 above 1, 3t² - 2t³ between: no kinks for the terrain grid to cut."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _knee(u) -> np.ndarray:
    """max(u, 0) with its knee rounded over |u| < KNEE_M (a parabola: C1)."""
    a = KNEE_M
    return np.where(u <= -a, 0.0, np.where(u >= a, u, (u + a) ** 2 / (4 * a)))
