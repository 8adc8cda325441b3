"""One sample's maps binned: the window maps A (past to present) and B (after the present)
of a sample, around its present pose, into x = bin(A) and x* = bin(A) + bin(B) for the
identity and every augmented copy (per-cell class counts, or unit mean embeddings)."""

from __future__ import annotations

import numpy as np

from . import augment as aug
from .bev import (
    FineMap,
    Grid,
    bin_counts,
    bin_sums,
    cell_index_xy,
    key_labels,
    to_uint16,
    world_to_ego_xy,
)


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
    # augmented copies move points anyway: float32 is precise enough there (1e-5 m at 100 m)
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
