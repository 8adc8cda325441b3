"""A uniform sample of a stream without holding the stream: the similarities a threshold is
fit on, drawn from every observed cell of a split."""

from __future__ import annotations

import numpy as np


class Reservoir:
    """A uniform sample without replacement of at most `k` values from a stream.

    Every streamed value carries a uniform random key; the sample is the `k` smallest keys
    seen, kept without holding the stream: once full, only keys below the current cut can
    enter. The result depends only on the keys, so a fixed seed gives a fixed sample.
    """

    def __init__(self, k: int):
        self.k = k
        self.keys = np.empty(0)
        self.values = np.empty(0, np.float32)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_n = 0
        self.cut = np.inf

    def add(self, keys: np.ndarray, values: np.ndarray) -> None:
        if np.isfinite(self.cut):
            keep = keys < self.cut
            keys, values = keys[keep], values[keep]
        if len(keys):
            self._pending.append((keys, values))
            self._pending_n += len(keys)
            if self._pending_n > 2 * self.k:
                self._compact()

    def _compact(self) -> None:
        keys = np.concatenate([self.keys, *(k for k, _ in self._pending)])
        values = np.concatenate([self.values, *(v for _, v in self._pending)])
        self._pending, self._pending_n = [], 0
        if len(keys) > self.k:
            part = np.argpartition(keys, self.k - 1)[: self.k]
            keys, values = keys[part], values[part]
            self.cut = float(keys.max())
        order = np.argsort(keys, kind="stable")
        self.keys, self.values = keys[order], values[order]

    def result(self) -> np.ndarray:
        self._compact()
        return self.values
