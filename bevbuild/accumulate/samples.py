"""Present frames, chosen by distance travelled (the prior work's sample selection).

A present frame p needs at least `past` metres of travel before it and `future` metres after
it; consecutive presents are at least `spacing` metres of travel apart, the first one as early
as allowed. The past window of p starts at the last frame at least `past` metres before it,
the future window ends at the first frame at least `future` metres after it:
x = frames [start, p], x* = frames [start, end].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def travelled(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative distance (m) along the sensor positions, 0 at the first frame."""
    if len(poses) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass(frozen=True)
class Windows:
    present: np.ndarray  # (S,) frame indices (positions in the log, not frame ids)
    start: np.ndarray  # (S,) first frame of the past window
    end: np.ndarray  # (S,) last frame of the future window

    def __len__(self) -> int:
        return len(self.present)


class TooShort(Exception):
    def __init__(self, length: float, needed: float):
        self.length, self.needed = length, needed
        super().__init__(f"travels {length:.1f} m, {needed - length:.1f} m short of {needed:.1f} m")


def select_windows(dist: np.ndarray, past: float, future: float, spacing: float) -> Windows:
    """The sample windows of a sequence with cumulative travel `dist`; raises TooShort."""
    total = float(dist[-1]) if len(dist) else 0.0
    eps = 1e-9
    # candidate presents: enough travel before and after
    ok = (dist - dist[0] >= past - eps) & (total - dist >= future - eps) if len(dist) else dist > 0
    candidates = np.flatnonzero(ok)
    if len(candidates) == 0:
        raise TooShort(total, past + future)
    picked = []
    last = -np.inf
    # a Python loop over candidate frames (not points): spacing is a running condition
    for p in candidates:
        if dist[p] - last >= spacing - eps:
            picked.append(p)
            last = dist[p]
    present = np.asarray(picked, dtype=np.int64)
    start = np.searchsorted(dist, dist[present] - past + eps, side="right") - 1
    end = np.searchsorted(dist, dist[present] + future - eps, side="left")
    return Windows(present, np.clip(start, 0, None), np.clip(end, None, len(dist) - 1))
