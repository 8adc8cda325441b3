"""The public PyTorch Dataset over a `bevbuild-bev/1` store (docs/api.md): each item is a
sample's record as tensors, the maps as a model reads them.

`TorchDataset(path)[k]` is a dict:

- `present`, `future`: x and x* (K, H/f, W/f) float32. mode "dense": K = D, the cell
  embeddings normalise(counts @ E), zero where unobserved. mode "counts": K = C, counts /
  |counts @ E| per cell, so einsum("chw,cd->dhw", x, E) is the dense map exactly.
- `mask_all`, `mask_unobs`: (H/f, W/f) bool, the benchmark's masks (observed in x*; observed in
  x* and not in x); a pooled cell is observed when any of its cells is.
- `index` (the sample id), `sequence_index`, `frame`, `copy` int64 tensors, `original` a
  bool tensor, `pose` (4, 4) float64, `augmentation` (6,) float32, `sequence` a str.

`downsample` f sums counts (embeddings, for a dense store) over f x f blocks before normalising,
as the benchmark pools x for a coarser predictor. `originals_only` keeps the original samples
(copy 0) and drops the augmented copies; `transform(item) -> item` runs last, in the worker.
The store opens lazily in each process, so DataLoader workers can fork or spawn.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .cell_embedding import counts_to_embedding, gram, l2_normalise, normalised_counts
from .dataset import MODES, BevStore, downsample_sum, open_dataset
from .errors import BevbuildError


class TorchDataset(Dataset):
    """Sample records of a dataset as tensors; see the module docstring for an item's keys."""

    def __init__(
        self,
        path: str | Path,
        *,
        mode: str = "dense",
        downsample: int = 1,
        originals_only: bool = False,
        transform: Callable[[dict[str, Any]], Any] | None = None,
    ):
        self.path = Path(path)
        store = open_dataset(self.path)
        if mode not in MODES:
            raise BevbuildError(f"mode must be one of {MODES}, got {mode!r}", self.path)
        if mode == "counts" and store.mode != "counts":
            raise BevbuildError(
                "counts mode needs a counts dataset (this one is open-vocabulary)", self.path
            )
        grid = store.grid_size
        if downsample < 1 or grid % downsample:
            raise BevbuildError(
                f"downsample {downsample} does not divide the grid size {grid}", self.path
            )
        self.mode = mode
        self.downsample = int(downsample)
        self.attrs = store.attrs
        self._table = store.embedding_table.astype(np.float32)
        self._gram = gram(self._table)
        self.embedding_table = torch.from_numpy(self._table.copy())
        self.dim = int(self._table.shape[1])
        self.num_classes = int(self._table.shape[0])
        self.grid_size = grid // self.downsample
        self.transform = transform
        # The rows read: every sample, or the originals only (their ids, in order).
        self.indices = np.flatnonzero(store.copies() == 0) if originals_only else None
        self._len = len(store) if self.indices is None else len(self.indices)
        self._store: BevStore | None = None

    def __len__(self) -> int:
        return self._len

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_store"] = None  # each process opens its own
        return state

    @property
    def store(self) -> BevStore:
        if self._store is None:
            self._store = open_dataset(self.path)
        return self._store

    def sample_id(self, k: int) -> int:
        """The dataset row of item k."""
        if not -self._len <= k < self._len:
            raise IndexError(k)
        k = int(k) % self._len
        return k if self.indices is None else int(self.indices[k])

    def stored_maps(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(present, future) of dataset row i as float32 (H/f, W/f, K), summed over f x f
        blocks."""
        raw = self.store.raw_maps(i)
        return tuple(downsample_sum(m.astype(np.float32), self.downsample) for m in raw)

    def convert(self, m: np.ndarray) -> np.ndarray:
        """One map of `stored_maps` as the model reads it: (K, H/f, W/f) of this mode."""
        if self.mode == "counts":
            out = normalised_counts(m, self._gram)  # the D-dim map is never formed
        elif self.attrs.get("mode") == "counts":
            out = counts_to_embedding(m, self._table)
        else:
            out = l2_normalise(m)
        return np.ascontiguousarray(out.transpose(2, 0, 1))

    def __getitem__(self, k: int):
        i = self.sample_id(k)
        present, future = self.stored_maps(i)
        info = self.store.sample_info(i)
        seen_x, seen_xs = present.any(axis=-1), future.any(axis=-1)
        item = {
            "present": torch.from_numpy(self.convert(present)),
            "future": torch.from_numpy(self.convert(future)),
            "mask_all": torch.from_numpy(seen_xs),
            "mask_unobs": torch.from_numpy(seen_xs & ~seen_x),
            "index": torch.tensor(i, dtype=torch.int64),
            "sequence": info["sequence"],
            "sequence_index": torch.tensor(info["sequence_index"], dtype=torch.int64),
            "frame": torch.tensor(info["frame"], dtype=torch.int64),
            "copy": torch.tensor(info["copy"], dtype=torch.int64),
            "original": torch.tensor(info["copy"] == 0),
            "pose": torch.from_numpy(np.asarray(info["pose"], np.float64)),
            "augmentation": torch.from_numpy(np.asarray(info["augmentation"], np.float32)),
        }
        return item if self.transform is None else self.transform(item)
