"""The fine world map of weighted points and its vectorised binning into BEV grids.

Points are accumulated once per frame into a sparse map of the world plane, finer than a BEV
cell: one entry per (fine cell, class) with the number of points and the sum of their offsets
in the cell (so each entry sits at the centroid of its points). Offsets are fixed-point
integers (cell / 2^20), so adding and removing frames is exact and an entry's centroid does
not depend on the order frames came and went. A sample bins the entries of its window, so
its cost is the area of the window, not the number of frames in it.
Open-vocabulary maps key entries by fine cell alone and carry the sum of the points'
embeddings instead of a class.

Grid convention (bevbuild-bev/1): ego at cell (H//2, W//2), heading up: row 0 is the far
front (+x), columns increase to the right (-y); cell (i, j) spans
x in ((H/2 - i - 1) res, (H/2 - i) res], y likewise with W and j.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_LABEL_BITS = 10
_XY_BITS = 26
_OFFSET = 1 << (_XY_BITS - 1)
_LABEL_MASK = (1 << _LABEL_BITS) - 1
MAX_CLASSES = 1 << _LABEL_BITS
COUNT_MAX = np.iinfo(np.uint16).max
_Q = float(1 << 20)  # fixed-point steps per fine cell; sums stay exact in float64 below 2^53


@dataclass(frozen=True)
class Grid:
    """A BEV grid of size x size cells of `resolution` m, and the fine map's cell (m)."""

    size: int
    resolution: float
    fine: float  # fine map cell (m)

    @property
    def span(self) -> float:
        return self.size * self.resolution


def fine_cell(cfg, mode: str) -> float:
    """The fine map's cell of an [accumulate] section: resolution / fine_factor; the BEV cell
    itself for open-vocabulary logs, whose entries each carry a D-vector."""
    return cfg.resolution_m / (cfg.fine_factor if mode == "counts" else 1)


def encode(ix: np.ndarray, iy: np.ndarray, label: np.ndarray | None) -> np.ndarray:
    """int64 keys ordering entries by fine cell, then class."""
    key = ((ix.astype(np.int64) + _OFFSET) << (_XY_BITS + _LABEL_BITS)) | (
        (iy.astype(np.int64) + _OFFSET) << _LABEL_BITS
    )
    if label is not None:
        key |= label.astype(np.int64)
    return key


def key_labels(keys: np.ndarray) -> np.ndarray:
    return keys & _LABEL_MASK


def key_cells(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ix = (keys >> (_XY_BITS + _LABEL_BITS)) - _OFFSET
    iy = ((keys >> _LABEL_BITS) & ((1 << _XY_BITS) - 1)) - _OFFSET
    return ix, iy


@dataclass
class FineMap:
    """Sparse, sorted (fine cell, class) entries: count, sum of offsets, [sum of h].

    A fine cell (ix, iy) spans x in (-(ix + 1) cell, -ix cell], half-open like the BEV cells,
    so fine cells nest in BEV cells whenever the grids align; a point's offset is
    (-ix cell - x) / cell in [0, 1), stored as an integer of 2^-20 steps.
    """

    keys: np.ndarray  # (n,) int64, sorted, unique
    count: np.ndarray  # (n,) int64
    sx: np.ndarray  # (n,) int64 sum of x offsets
    sy: np.ndarray  # (n,) int64 sum of y offsets
    cell: float = 1.0
    emb: np.ndarray | None = None  # (n, D) float32 sum of embeddings (open-vocabulary)

    def __len__(self) -> int:
        return len(self.keys)

    @classmethod
    def empty(cls, cell: float, dim: int | None = None) -> FineMap:
        emb = None if dim is None else np.zeros((0, dim), np.float32)
        z = np.zeros(0, np.int64)
        return cls(z, z, z, z, cell, emb)

    @classmethod
    def from_points(
        cls,
        xy: np.ndarray,
        cell: float,
        label: np.ndarray | None = None,
        emb: np.ndarray | None = None,
    ) -> FineMap:
        """Aggregate (N, 2) world points with class rows `label` or embeddings `emb`."""
        scaled = xy / -cell  # (= -xy / cell, to the bit: one pass fewer)
        ij = np.floor(scaled)
        q = np.clip(np.floor((scaled - ij) * _Q), 0, _Q - 1)  # offsets in [0, 1) cells
        ij = ij.astype(np.int64)
        keys = encode(ij[:, 0], ij[:, 1], label)
        # offsets as integers summed run by run of the sorted keys: exact (below 2^53, as
        # float sums of them were); embeddings summed in the points' order within a run
        order, starts = _runs(keys)
        sx, sy = np.ascontiguousarray(
            _run_sums(np.take(q, order, axis=0).astype(np.int64), starts).T
        )
        out = cls(keys[order[starts]], np.diff(starts, append=len(keys)), sx, sy, cell)
        if emb is not None:
            out.emb = np.zeros((len(starts), emb.shape[1]), np.float32)
            if len(starts):
                out.emb[:] = np.add.reduceat(emb.astype(np.float32)[order], starts, axis=0)
        return out

    def combined(self, add: list[FineMap], remove: list[FineMap]) -> FineMap:
        """This map plus the entries of `add` minus those of `remove` (which must be in it).

        Counts maps: one stable sort of all the entries (`_merged`); open-vocabulary maps: the
        delta is aggregated, then merged by binary search (float sums in a fixed order).
        """
        parts = [(m, 1) for m in add if len(m)] + [(m, -1) for m in remove if len(m)]
        if not parts:
            return self
        if len(parts) == 1 and parts[0][1] == 1 and len(self) == 0:
            return parts[0][0]
        if self.emb is None:
            return self._merged(parts)
        dkeys = np.concatenate([m.keys for m, _ in parts])
        uniq, inv = np.unique(dkeys, return_inverse=True)
        n = len(uniq)
        sign = np.concatenate([np.full(len(m), s, np.int64) for m, s in parts])
        dcount = np.bincount(
            inv, weights=np.concatenate([m.count for m, _ in parts]) * sign, minlength=n
        )
        dsx = np.bincount(inv, weights=np.concatenate([m.sx for m, _ in parts]) * sign, minlength=n)
        dsy = np.bincount(inv, weights=np.concatenate([m.sy for m, _ in parts]) * sign, minlength=n)
        demb = None
        if self.emb is not None:
            stacked = np.concatenate([m.emb * s for m, s in parts])
            demb = _segment_sum(inv, stacked, n)
        dcount, dsx, dsy = (np.rint(v).astype(np.int64) for v in (dcount, dsx, dsy))

        pos = np.searchsorted(self.keys, uniq)
        found = pos < len(self.keys)
        found[found] = self.keys[pos[found]] == uniq[found]
        count, sx, sy = self.count.copy(), self.sx.copy(), self.sy.copy()
        hit = pos[found]
        count[hit] += dcount[found]
        sx[hit] += dsx[found]
        sy[hit] += dsy[found]
        emb = None
        if self.emb is not None:
            emb = self.emb.copy()
            emb[hit] += demb[found]
        new = ~found
        if new.any():
            at = pos[new]
            keys = np.insert(self.keys, at, uniq[new])
            count = np.insert(count, at, dcount[new])
            sx = np.insert(sx, at, dsx[new])
            sy = np.insert(sy, at, dsy[new])
            if emb is not None:
                emb = np.insert(emb, at, demb[new], axis=0)
        else:
            keys = self.keys
        keep = count > 0
        if not keep.all():
            keys, count, sx, sy = keys[keep], count[keep], sx[keep], sy[keep]
            if emb is not None:
                emb = emb[keep]
        return FineMap(keys, count, sx, sy, self.cell, emb)

    def _merged(self, parts: list[tuple[FineMap, int]]) -> FineMap:
        """`combined` of a counts map: every part's entries (each part sorted) in one stable
        sort, which runs over the sorted parts, and summed per key (integers: exact)."""
        every = ([(self, 1)] if len(self) else []) + parts
        keys = np.concatenate([m.keys for m, _ in every])
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        first = np.empty(len(keys), bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        starts = np.flatnonzero(first)

        def summed(name: str) -> np.ndarray:
            values = [getattr(m, name) if sign > 0 else -getattr(m, name) for m, sign in every]
            return np.add.reduceat(np.concatenate(values)[order], starts)

        count, sx, sy = summed("count"), summed("sx"), summed("sy")
        keep = count > 0
        return FineMap(keys[starts][keep], count[keep], sx[keep], sy[keep], self.cell)

    def centroid_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """World x and y (n,) of each entry's points' centroid."""
        ix, iy = key_cells(self.keys)
        n = self.count * _Q
        return -(ix + self.sx / n) * self.cell, -(iy + self.sy / n) * self.cell

    def centroids(self) -> np.ndarray:
        """(n, 2) world x, y of each entry's points' centroid."""
        return np.stack(self.centroid_xy(), axis=1)


def _runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An order sorting int64 `keys` and the start of each run of equal keys in it.

    Where the keys' cells span few enough bits (a sweep's do), each key is packed with its
    position into one int64 (x and y relative to their minima, the class, the position) and
    sorted by value: a sort of plain integers, about half the time of np.unique's argsort, in
    key order and, among equal keys, position order (as a stable sort). Otherwise a stable
    argsort of the keys.
    """
    n = len(keys)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    iy = (keys >> _LABEL_BITS) & ((1 << _XY_BITS) - 1)
    y0 = int(iy.min())
    y_bits = (int(iy.max()) - y0).bit_length()
    x0 = int(keys.min()) >> (_XY_BITS + _LABEL_BITS)  # (x is the keys' leading field)
    x_bits = ((int(keys.max()) >> (_XY_BITS + _LABEL_BITS)) - x0).bit_length()
    at_bits = (n - 1).bit_length()
    if x_bits + y_bits + _LABEL_BITS + at_bits > 63:
        order = np.argsort(keys, kind="stable")
        packed = keys[order]
    else:
        packed = keys >> (_XY_BITS + _LABEL_BITS)
        packed -= x0
        packed <<= y_bits
        iy -= y0
        packed |= iy
        packed <<= _LABEL_BITS
        packed |= keys & _LABEL_MASK
        packed <<= at_bits
        packed |= np.arange(n)
        packed.sort()
        order = packed & ((1 << at_bits) - 1)
        packed >>= at_bits  # the packed keys: ordered and equal as the keys are
    first = np.empty(n, bool)
    first[0] = True
    np.not_equal(packed[1:], packed[:-1], out=first[1:])
    return order, np.flatnonzero(first)


def _run_sums(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Sums of int64 `values` (along axis 0) over the runs beginning at `starts`: as
    np.add.reduceat, by differences of one cumulative sum (exact in int64)."""
    if len(values) == 0:
        return np.zeros(values.shape, np.int64)
    total = np.cumsum(values, axis=0)
    out = total[np.append(starts[1:] - 1, len(values) - 1)]
    out[1:] -= out[:-1].copy()
    return out


def _segment_sum(inv: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Row sums of `values` grouped by `inv` (0 <= inv < n)."""
    order = np.argsort(inv, kind="stable")
    sorted_inv = inv[order]
    starts = np.flatnonzero(np.r_[True, sorted_inv[1:] != sorted_inv[:-1]]) if len(inv) else []
    out = np.zeros((n, values.shape[1]), np.float32)
    if len(inv):
        out[sorted_inv[starts]] = np.add.reduceat(values[order], starts, axis=0)
    return out


def world_to_ego_xy(x: np.ndarray, y: np.ndarray, pose: np.ndarray):
    """World x, y -> the present frame's heading-up plane: translate to the sensor, undo yaw.

    Only the yaw of the pose is used (a BEV is a projection along the world vertical).
    """
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x - pose[0, 3], y - pose[1, 3]
    return c * dx + s * dy, c * dy - s * dx


def world_to_ego(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 2) world x, y -> (N, 2) ego frame, heading up (see `world_to_ego_xy`)."""
    return np.stack(world_to_ego_xy(xy[:, 0], xy[:, 1], pose), axis=1)


def cell_index_xy(x: np.ndarray, y: np.ndarray, grid: int, resolution: float) -> np.ndarray:
    """(N,) flat cell index i * W + j of ego-frame points, -1 outside the grid.

    i = H/2 - ceil(x / res): rounding the point before adding H/2 keeps a point just inside a
    cell's far edge in that cell (floor(H/2 - x / res) can round it over the edge).
    """
    half = grid / 2
    if grid % 2 == 0:
        i = half - np.ceil(x / resolution)
        j = half - np.ceil(y / resolution)
    else:
        i = np.floor(half - x / resolution)
        j = np.floor(half - y / resolution)
    ok = (i >= 0) & (i < grid) & (j >= 0) & (j < grid)
    return np.where(ok, i * grid + j, -1).astype(np.int64)


def cell_index(xy: np.ndarray, grid: int, resolution: float) -> np.ndarray:
    return cell_index_xy(xy[:, 0], xy[:, 1], grid, resolution)


def bin_counts(
    cells: np.ndarray,
    labels: np.ndarray,
    weights: np.ndarray,
    grid: int,
    num_classes: int,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W, C) uint32 per-cell class counts of entries at flat `cells` (-1 = outside),
    added to `out` when given (np.add.at into uint32: no float64 grid per call)."""
    dump = grid * grid * num_classes  # entries outside the grid go to one extra bin
    flat = cells * num_classes
    flat += labels
    flat[cells < 0] = dump
    if out is None:
        out = np.zeros(dump + 1, np.uint32)
    else:
        out = np.concatenate([out.reshape(-1), np.zeros(1, np.uint32)])
    np.add.at(out, flat, weights.astype(np.uint32, copy=False))
    return out[:dump].reshape(grid, grid, num_classes)


def bin_sums(cells: np.ndarray, values: np.ndarray, weights: np.ndarray, grid: int):
    """((H, W, D) float32 sums of `values`, (H, W) float64 sums of `weights`) per cell."""
    ok = cells >= 0
    sums = _segment_sum(cells[ok], values[ok], grid * grid).reshape(grid, grid, -1)
    n = np.bincount(cells[ok], weights=weights[ok], minlength=grid * grid).reshape(grid, grid)
    return sums, n


def to_uint16(counts: np.ndarray) -> tuple[np.ndarray, int]:
    """Counts as uint16, saturating; and how many entries saturated."""
    if counts.size == 0 or counts.max() <= COUNT_MAX:
        return counts.astype(np.uint16), 0
    over = int(np.count_nonzero(counts > COUNT_MAX))
    return np.minimum(counts, COUNT_MAX).astype(np.uint16), over
