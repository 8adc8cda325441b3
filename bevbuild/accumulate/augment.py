"""Training augmentation on point coordinates, before binning (no map is resampled).

Parameters of one copy, stored per sample as float32 `[rotation_rad, tx_m, ty_m, zoom, warp_x,
warp_y]` (identity `[0, 0, 0, 1, 0, 0]`). A point at ego-frame (x, y), metres, heading up, goes to

    (x1, y1) = zoom * (R(rotation) (x, y) + (tx, ty))
    x2 = x1 + warp_x * max(0, 1 - (2 x1 / S)^2),   y2 likewise with warp_y

with S = grid_size * resolution_m the side of the grid. The warp is the prior work's quadratic
warp of the plane: it fixes the grid's edges and moves its centre line by warp metres, and is
monotone for |warp| < S / 4 (sampled: at most 0.15 S).

Sampling (`AugmentConfig`): rotation uniform in [-pi, pi); translation uniform in a disc of
`max_translation_m`; zoom = 1 + N(0, zoom_std) clipped to 1 +- 2 zoom_std; warp offsets of
magnitude N(0.15 * m, m) with m = 0.30 * S / 2 the largest, set to m beyond it, random sign.
"""

from __future__ import annotations

import numpy as np

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0], dtype=np.float32)
WARP_MAX_RATIO = 0.30  # of half the grid side (prior work: 0.30 * 128 px on 256 px)
WARP_MEAN_RATIO = 0.15  # of the maximum


def sample_augmentations(rng: np.random.Generator, n: int, config, span_m: float) -> np.ndarray:
    """(n, 6) float32 parameters drawn from `config` (an AugmentConfig)."""
    out = np.tile(IDENTITY, (n, 1)).astype(np.float64)
    if n == 0:
        return out.astype(np.float32)
    if config.rotation:
        out[:, 0] = rng.uniform(-np.pi, np.pi, n)
    radius = config.max_translation_m * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    out[:, 1], out[:, 2] = radius * np.cos(phi), radius * np.sin(phi)
    sd = config.zoom_std
    out[:, 3] = np.clip(1.0 + rng.normal(0.0, sd, n), 1 - 2 * sd, 1 + 2 * sd) if sd > 0 else 1.0
    if config.warp:
        wmax = WARP_MAX_RATIO * span_m / 2
        mag = rng.normal(WARP_MEAN_RATIO * wmax, wmax, (n, 2))
        mag = np.where(np.abs(mag) > wmax, wmax, mag)
        sign = np.where(rng.uniform(0, 1, (n, 2)) < 0.5, -1.0, 1.0)
        out[:, 4:6] = mag * sign
    return out.astype(np.float32)


def apply_xy(x: np.ndarray, y: np.ndarray, params: np.ndarray, span_m: float):
    """Ego-frame x, y (N,) -> augmented x, y (float64)."""
    rot, tx, ty, zoom, wx, wy = (float(v) for v in np.asarray(params, np.float32))
    c, s = zoom * np.cos(rot), zoom * np.sin(rot)
    x, y = c * x - s * y + zoom * tx, s * x + c * y + zoom * ty
    if wx:
        x = x + wx * np.maximum(0.0, 1.0 - (2.0 * x / span_m) ** 2)
    if wy:
        y = y + wy * np.maximum(0.0, 1.0 - (2.0 * y / span_m) ** 2)
    return x, y


def apply(xy: np.ndarray, params: np.ndarray, span_m: float) -> np.ndarray:
    """(N, 2) ego-frame coordinates -> augmented coordinates (float64)."""
    return np.stack(apply_xy(xy[:, 0], xy[:, 1], params, span_m), axis=1)


def augmented_cells(
    x: np.ndarray, y: np.ndarray, params: np.ndarray, span_m: float, grid: int, resolution: float
) -> np.ndarray:
    """`bev.cell_index_xy(*apply_xy(x, y, params, span_m), grid, resolution)` for an even grid,
    fused with in-place operations (the hot loop of augmented binning)."""
    rot, tx, ty, zoom, wx, wy = (float(v) for v in np.asarray(params, np.float32))
    c, s = zoom * np.cos(rot), zoom * np.sin(rot)
    xr = x * c
    xr -= s * y
    xr += zoom * tx
    yr = x * s
    yr += c * y
    yr += zoom * ty
    for v, w in ((xr, wx), (yr, wy)):
        if w:
            t = v * (2.0 / span_m)
            np.multiply(t, t, out=t)
            np.subtract(1.0, t, out=t)
            np.maximum(t, 0.0, out=t)
            t *= w
            v += t
    for v in (xr, yr):  # i = H/2 - ceil(x / res)
        v /= resolution
        np.ceil(v, out=v)
        np.subtract(grid // 2, v, out=v)
    ok = (xr >= 0) & (xr < grid) & (yr >= 0) & (yr < grid)
    xr *= grid
    xr += yr
    cells = xr.astype(np.int64)
    cells[~ok] = -1
    return cells


def is_identity(params: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(params, np.float32), IDENTITY))
