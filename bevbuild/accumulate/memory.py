"""What one accumulate task needs in memory, estimated before anything is allocated.

A task bins one sample at a time: every copy's x and x* (copies × 2 maps of H × W × depth,
uint16 counts or float16 vectors) plus the working arrays of one copy (uint32 counts, or
float64 sums for open-vocabulary maps, and their temporaries). A recipe whose grid cannot
fit is refused with one line naming the key, before any work or any `bev/.partial`.
"""

from __future__ import annotations

from ..errors import BevbuildError
from ..memory import available_bytes


def task_bytes(grid: int, depth: int, copies: int, mode: str) -> int:
    """Peak bytes of the maps one accumulate task holds for a sample of `copies` copies."""
    cells = grid * grid * depth
    maps = 2 * copies * cells * 2  # presents + futures, 2-byte values
    work = 3 * cells * 4 if mode == "counts" else 4 * cells * 8
    return maps + work


def check_fits(
    grid: int,
    depth: int,
    copies: int,
    mode: str,
    workers: int,
    source: str,
    available: int | None = None,
) -> int:
    """The estimate for `workers` tasks at once; BevbuildError naming `accumulate.grid_size`
    when it exceeds the available memory."""
    need = task_bytes(grid, depth, copies, mode) * max(1, workers)
    have = available_bytes() if available is None else available
    if have is not None and need > have:
        what = "classes" if mode == "counts" else "embedding dims"
        raise BevbuildError(
            f"key 'accumulate.grid_size': {grid}x{grid} cells x {depth} {what} x {copies} "
            f"copies need about {need / 1e9:.1f} GB for {max(1, workers)} worker(s), more than "
            f"the {have / 1e9:.1f} GB available (a smaller grid_size or fewer workers)",
            source,
        )
    return need
