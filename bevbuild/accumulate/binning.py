"""One sample's maps binned: the window maps A (past to present) and B (after the present)
of a sample, around its present pose, into x = bin(A) and x* = bin(A) + bin(B) for the
identity and every augmented copy (per-cell class counts, or unit mean embeddings).

Counts on an even grid (`CountsBinner`, the stage's path) go through the entries in blocks
that stay in a core's cache, with buffers kept from sample to sample: the entries' ego-frame
centroids once per sample, then every copy of a block at once, its (cell, class) bins added
straight into the counts (A, then B: x is read off between the two). Every value is the one
the plain path (`bin_sample_plain`: `augment.augmented_cells`, `bev.cell_index_xy`,
`bev.bin_counts`) computes, to the bit: the same float64 operations in the same order, then
integers, exact in float64. Measured against a bare np.bincount of the same entries by
`benchmarks/bench_accumulate.py bev`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import augment as aug
from .bev import (
    _LABEL_BITS,
    _LABEL_MASK,
    _OFFSET,
    _Q,
    _XY_BITS,
    COUNT_MAX,
    FineMap,
    Grid,
    bin_counts,
    bin_sums,
    cell_index_xy,
    key_labels,
    to_uint16,
    world_to_ego_xy,
)

BLOCK = 1 << 15  # entries per block: a block's float64 temporaries stay in a core's L2


def view_radius(params: np.ndarray, span: float) -> float:
    """Radius around the ego beyond which no point of any copy can land in the grid."""
    half_diag = span / 2 * np.sqrt(2)
    warp = np.abs(params[:, 4:6]).max(initial=0) * np.sqrt(2)
    shift = np.hypot(params[:, 1], params[:, 2]).max(initial=0)
    zoom = params[:, 3].min(initial=1)
    return float((half_diag + warp) / zoom + shift + 1e-6)


def bin_sample(
    a_map: FineMap,
    b_map: FineMap,
    pose: np.ndarray,
    params: np.ndarray,
    grid: Grid,
    depth: int,
    *,
    dense: bool,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Both maps of every copy (`params`: (copies, 6), augment.py) of one sample around its
    present `pose`: (present, future, saturated cells). `depth`: the classes of a counts map
    (uint16 counts), the embedding dimension of a dense one (float16 unit vectors)."""
    if not dense and grid.size % 2 == 0:
        return CountsBinner(grid, depth, len(params))(a_map, b_map, pose, params)
    return bin_sample_plain(a_map, b_map, pose, params, grid, depth, dense=dense)


class CountsBinner:
    """`bin_sample` for counts on an even grid, keeping its buffers from call to call: one
    per task. The maps it returns are its own buffers, valid until the next call.

    Every copy of a block of entries is computed at once, as rows of (copies, block)
    arrays, and binned by one `np.add.at` into uint16 counts of every copy with a border
    of one cell all round (an entry outside the grid is clipped into it, and the border is
    never read). Alongside, each cell's total over its classes in uint32: where a total
    passes COUNT_MAX a class count may have too, and that copy is binned again the plain way
    (saturating), so the uint16 counts are exact wherever they are kept.
    """

    def __init__(self, grid: Grid, depth: int, copies: int):
        if grid.size % 2:
            raise ValueError("CountsBinner bins even grids (bin_sample_plain the others)")
        self.grid, self.depth, self.copies = grid, depth, copies
        side = grid.size + 2
        self.counts = np.zeros((copies, side, side, depth), np.uint16)
        self.totals = np.zeros((copies, side, side), np.uint32)
        self.presents = np.empty((copies, grid.size, grid.size, depth), np.uint16)
        self.futures = np.empty_like(self.presents)
        self.block = max(256, BLOCK // copies)  # entries a block: copies x block values
        rows = (copies, self.block)
        self._xy, self._t = np.empty((2, *rows)), np.empty(rows)
        self._f = [self._xy[0], self._xy[1], self._t]
        self._cell, self._flat = np.empty(rows, np.int64), np.empty(rows, np.int64)
        self._w16, self._w32 = np.empty(rows, np.uint16), np.empty(rows, np.uint32)
        self._entries = 0

    def _reserve(self, n: int) -> None:
        """Per-entry arrays of a sample: ego x, y (float64), the same rounded to float32 (the
        augmented copies' inputs), class row and weight (0: too far to land in any copy)."""
        if n > self._entries:
            n = max(n, int(self._entries * 1.25))
            self._x, self._y = np.empty(n), np.empty(n)
            self._x32, self._y32 = np.empty(n, np.float32), np.empty(n, np.float32)
            self._label = np.empty(n, np.int64)
            self._weight = np.empty(n, np.uint32)
            self._entries = n

    def __call__(
        self, a_map: FineMap, b_map: FineMap, pose: np.ndarray, params: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int]:
        params = np.asarray(params, np.float32)
        if len(params) != self.copies:
            raise ValueError(f"{len(params)} copies, the binner bins {self.copies}")
        na, n = len(a_map), len(a_map) + len(b_map)
        self._reserve(n)
        radius = view_radius(params, self.grid.span)
        self._ego(a_map, 0, pose, radius)
        self._ego(b_map, na, pose, radius)
        inner = (slice(None), slice(1, -1), slice(1, -1))
        counts, totals = self.counts, self.totals
        rows = _Rows.of(params, self.grid)
        for lo, hi, out in ((0, na, self.presents), (na, n, self.futures)):
            for b in range(lo, hi, self.block):
                self._add(b, min(b + self.block, hi), rows)
            np.copyto(out, counts[inner])
        over = totals[inner].reshape(self.copies, -1).max(axis=1, initial=0) > COUNT_MAX
        counts.fill(0)
        totals.fill(0)
        saturated = 0
        for c in np.flatnonzero(over):  # a cell of more than COUNT_MAX points: bin it plainly
            p, f, saturated_c = bin_sample_plain(
                a_map, b_map, pose, params[c : c + 1], self.grid, self.depth, dense=False
            )
            self.presents[c], self.futures[c] = p[0], f[0]
            saturated += saturated_c
        return self.presents, self.futures, saturated

    def _ego(self, m: FineMap, at: int, pose: np.ndarray, radius: float) -> None:
        """Entries [at, at + len(m)): `bev.world_to_ego_xy(*m.centroid_xy(), pose)` block by
        block, their class rows, and their weights (0 beyond `radius`: no copy bins them)."""
        yaw = np.arctan2(pose[1, 0], pose[0, 0])
        cos, sin = np.cos(yaw), np.sin(yaw)
        r2 = radius * radius
        x, y, t = (f.reshape(-1) for f in self._f)
        n_q, cell = self._flat.reshape(-1).view(np.float64), self._cell.reshape(-1)
        far = self._w16.reshape(-1).view(bool)
        step = len(x)
        for b in range(0, len(m), step):
            e = min(b + step, len(m))
            k, s = e - b, slice(at + b, at + e)
            xb, yb, nb, tb, cb, fb = x[:k], y[:k], n_q[:k], t[:k], cell[:k], far[:k]
            keys = m.keys[b:e]
            np.multiply(m.count[b:e], _Q, out=nb)
            # centroid: -(ix + sx / n) * cell, ix and iy decoded from the key (bev.key_cells)
            for out, sums, shift in ((xb, m.sx, _XY_BITS + _LABEL_BITS), (yb, m.sy, _LABEL_BITS)):
                np.divide(sums[b:e], nb, out=out)
                np.right_shift(keys, shift, out=cb)
                if shift == _LABEL_BITS:
                    cb &= (1 << _XY_BITS) - 1
                cb -= _OFFSET
                out += cb
                np.negative(out, out=out)
                out *= m.cell
            xb -= pose[0, 3]
            yb -= pose[1, 3]
            ex, ey = self._x[s], self._y[s]
            np.multiply(xb, cos, out=ex)  # c dx + s dy, c dy - s dx
            np.multiply(yb, sin, out=tb)
            ex += tb
            np.multiply(yb, cos, out=ey)
            np.multiply(xb, sin, out=tb)
            ey -= tb
            np.multiply(ex, ex, out=tb)  # x x + y y <= r r: near enough to land in a copy
            np.multiply(ey, ey, out=nb)
            tb += nb
            np.greater(tb, r2, out=fb)
            np.copyto(self._x32[s], ex, casting="same_kind")
            np.copyto(self._y32[s], ey, casting="same_kind")
            np.bitwise_and(keys, _LABEL_MASK, out=self._label[s])
            np.copyto(self._weight[s], m.count[b:e], casting="unsafe")
            self._weight[s][fb] = 0

    def _add(self, b: int, e: int, rows: _Rows) -> None:
        """Bin entries [b, e) in every copy: the cell of `bev.cell_index_xy` (the identity)
        or `augment.augmented_cells` (the others) by the same float64 operations, then exact
        integers: row + 1 = H/2 + 1 - ceil(x / res), clipped into the border."""
        k = e - b
        size, res = self.grid.size, self.grid.resolution
        half = size // 2
        xy, t = self._xy[:, :, :k], self._t[:, :k]
        bx, by = xy
        ni = rows.identities
        if ni:
            np.divide(self._x[b:e], res, out=bx[0])
            np.divide(self._y[b:e], res, out=by[0])
            bx[1:ni], by[1:ni] = bx[0], by[0]
        if ni < len(bx):
            x32, y32 = self._x32[b:e], self._y32[b:e]
            xr, yr, tr = bx[ni:], by[ni:], t[ni:]
            np.multiply(x32, rows.cos, out=xr)
            np.multiply(rows.sin, y32, out=tr)
            xr -= tr
            xr += rows.shift_x
            np.multiply(x32, rows.sin, out=yr)
            np.multiply(rows.cos, y32, out=tr)
            yr += tr
            yr += rows.shift_y
            for v, w in ((xr, rows.warp_x), (yr, rows.warp_y)):
                # a copy without warp adds +0: the same cells (only a zero's sign can change)
                np.multiply(v, rows.two_over_span, out=tr)
                np.multiply(tr, tr, out=tr)
                np.subtract(1.0, tr, out=tr)
                np.maximum(tr, 0.0, out=tr)
                tr *= w
                v += tr
            xy[:, ni:] /= res
        np.ceil(xy, out=xy)
        np.subtract(half + 1, xy, out=xy)
        np.clip(xy, 0, size + 1, out=xy)
        bx *= size + 2
        bx += by
        cell, flat = self._cell[:, :k], self._flat[:, :k]
        np.copyto(cell, bx, casting="unsafe")
        cell += rows.offset
        np.multiply(cell, self.depth, out=flat)
        flat += self._label[b:e]
        w16, w32 = self._w16[:, :k], self._w32[:, :k]
        np.copyto(w32, self._weight[b:e])
        np.minimum(w32, COUNT_MAX, out=w16, casting="unsafe")
        # one dimension: np.add.at misreads values broadcast over 2-d indices (numpy 2.4)
        np.add.at(self.counts.reshape(-1), flat.reshape(-1), w16.reshape(-1))
        np.add.at(self.totals.reshape(-1), cell.reshape(-1), w32.reshape(-1))


@dataclass(frozen=True)
class _Rows:
    """A sample's copies as the rows `CountsBinner._add` computes: the identities first,
    then the augmented copies with their coefficients as columns (`augment.augmented_cells`'
    scalars, the same float64 values); `offset` places each row in its copy's counts."""

    identities: int
    offset: np.ndarray  # (copies, 1) each row's first cell in the counts
    cos: np.ndarray  # (augmented, 1) zoom cos(rotation)
    sin: np.ndarray
    shift_x: np.ndarray  # zoom tx
    shift_y: np.ndarray
    warp_x: np.ndarray
    warp_y: np.ndarray
    two_over_span: float

    @classmethod
    def of(cls, params: np.ndarray, grid: Grid) -> _Rows:
        identity = [aug.is_identity(p) for p in params]
        order = [c for c in range(len(params)) if identity[c]]
        order += [c for c in range(len(params)) if not identity[c]]
        cols: dict[str, list[float]] = {k: [] for k in ("cos", "sin", "sx", "sy", "wx", "wy")}
        for c in order[len(order) - (len(params) - sum(identity)) :]:
            rot, tx, ty, zoom, wx, wy = (float(v) for v in params[c])
            cols["cos"].append(zoom * np.cos(rot))
            cols["sin"].append(zoom * np.sin(rot))
            cols["sx"].append(zoom * tx)
            cols["sy"].append(zoom * ty)
            cols["wx"].append(wx)
            cols["wy"].append(wy)
        col = {k: np.array(v, np.float64).reshape(-1, 1) for k, v in cols.items()}
        side = grid.size + 2
        return cls(
            identities=sum(identity),
            offset=(np.array(order, np.int64) * side * side).reshape(-1, 1),
            cos=col["cos"],
            sin=col["sin"],
            shift_x=col["sx"],
            shift_y=col["sy"],
            warp_x=col["wx"],
            warp_y=col["wy"],
            two_over_span=2.0 / grid.span,
        )


def bin_sample_plain(
    a_map: FineMap,
    b_map: FineMap,
    pose: np.ndarray,
    params: np.ndarray,
    grid: Grid,
    depth: int,
    *,
    dense: bool,
) -> tuple[np.ndarray, np.ndarray, int]:
    """`bin_sample` written plainly, map by map and copy by copy: open-vocabulary maps and odd
    grids go this way, and it is what `CountsBinner` is held to."""
    radius = view_radius(params, grid.span)
    parts = []
    for m in (a_map, b_map):
        x, y = world_to_ego_xy(*m.centroid_xy(), pose)
        near = x * x + y * y <= radius * radius
        parts.append(
            (
                x[near],
                y[near],
                m.count[near].astype(np.float64 if dense else np.uint32),
                None if dense else key_labels(m.keys[near]),
                m.emb[near] if dense else None,
            )
        )
    n, size = len(params), grid.size
    dtype = np.float16 if dense else np.uint16
    presents = np.empty((n, size, size, depth), dtype)
    futures = np.empty_like(presents)
    saturated = 0
    # augmented copies start from float32 coordinates (1e-5 m at 100 m), then float64 math
    parts32 = [(x.astype(np.float32), y.astype(np.float32), *rest) for x, y, *rest in parts]
    for c, copy in enumerate(params):
        if aug.is_identity(copy):
            cells = [cell_index_xy(x, y, size, grid.resolution) for x, y, *_ in parts]
        elif size % 2 == 0:
            cells = [
                aug.augmented_cells(x, y, copy, grid.span, size, grid.resolution)
                for x, y, *_ in parts32
            ]
        else:
            cells = [
                cell_index_xy(*aug.apply_xy(x, y, copy, grid.span), size, grid.resolution)
                for x, y, *_ in parts32
            ]
        (_, _, wa, la, ea), (_, _, wb, lb, eb) = parts
        if dense:
            sa, na = bin_sums(cells[0], ea, wa, size)
            sb, nb = bin_sums(cells[1], eb, wb, size)
            presents[c] = unit_mean(sa, na)
            futures[c] = unit_mean(sa + sb, na + nb)
        else:
            counts_a = bin_counts(cells[0], la, wa, size, depth)
            counts_f = bin_counts(cells[1], lb, wb, size, depth, out=counts_a)
            presents[c], sat_p = to_uint16(counts_a)
            futures[c], sat_f = to_uint16(counts_f)
            saturated += sat_p + sat_f
    return presents, futures, saturated


def unit_mean(sums: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The embedding sums of cells as float16 unit vectors (zero where a cell is empty)."""
    norm = np.linalg.norm(sums, axis=-1, keepdims=True)
    ok = (norm > 0) & (n[..., None] > 0)
    return np.divide(sums, norm, out=np.zeros_like(sums), where=ok).astype(np.float16)
