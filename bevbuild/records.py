"""The public, torch-free reader of a `bevbuild-bev/1` dataset (docs/api.md):
`bevbuild.open_dataset(path)` gives the dataset's metadata, and `reader[i]` sample i as a
`Sample` record, read from the store when it is asked for (one sample's chunks, nothing else).

A record holds the maps as stored (class counts, or dense unit vectors for an open-vocabulary
store), the benchmark's two masks (docs/metrics.md: All = cells observed in x*, Unobs. = cells
observed in x* and not in x), and where the sample comes from. `reader.embedding(m)` turns a
stored map into cell embeddings, normalise(counts @ E), as every stage does.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .cell_embedding import counts_to_embedding
from .dataset import BevStore
from .dataset import open_dataset as open_store


def observed(stored: np.ndarray) -> np.ndarray:
    """(H, W) bool: cells of a stored map (H, W, C|D) with a point (counts) or a vector."""
    return np.asarray(stored).any(axis=-1)


@dataclass(frozen=True)
class Sample:
    """One sample of a dataset, as stored."""

    index: int  # the sample id: its row in the dataset (what the benchmark's sample_id says)
    present: np.ndarray  # x: (H, W, C) uint16 class counts, or (H, W, D) float16 unit vectors
    future: np.ndarray  # x*: the same, past and future window
    mask_all: np.ndarray  # (H, W) bool: observed in x* (the mask All)
    mask_unobs: np.ndarray  # (H, W) bool: observed in x*, not in x (the mask Unobs.)
    pose: np.ndarray  # (4, 4) float64: the present sensor pose in the world
    sequence: str  # the sequence it was accumulated from
    frame: int  # the present frame's id in that sequence's log
    copy: int  # 0: the original; 1..K: its augmented copies
    augmentation: np.ndarray  # (6,) [rotation_rad, tx_m, ty_m, zoom, warp_x, warp_y]

    @property
    def original(self) -> bool:
        """True for the original sample, False for an augmented copy."""
        return self.copy == 0


class DatasetReader:
    """A `bevbuild-bev/1` dataset: its metadata, and `reader[i]` -> `Sample` (read lazily).

    Opening reads the attributes and the (C, D) embedding table only, and checks the store
    (a damaged or foreign one is a `BevbuildError` naming it)."""

    def __init__(self, path: str | Path):
        self.store: BevStore = open_store(path)
        self.path = self.store.path

    # ---- metadata --------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.store)

    @property
    def attrs(self) -> dict[str, Any]:
        """Every attribute of the store (docs/formats.md), the resolved recipe included."""
        return self.store.attrs

    @property
    def mode(self) -> str:
        """ "counts" (class counts per cell) or "dense" (open-vocabulary unit vectors)."""
        return self.store.mode

    @property
    def grid_size(self) -> int:
        """H = W, cells."""
        return self.store.grid_size

    @property
    def resolution_m(self) -> float:
        """Metres per cell."""
        return self.store.resolution_m

    @property
    def class_names(self) -> list[str]:
        """The taxonomy's classes, in the rows of `embedding_table` (and channels of counts)."""
        return list(self.attrs.get("class_names", []))

    @property
    def embedding_table(self) -> np.ndarray:
        """(C, D) float32: each class's embedding h*."""
        return self.store.embedding_table

    @property
    def embedding_model(self) -> str:
        return str(self.attrs.get("embedding_model", ""))

    @property
    def dim(self) -> int:
        """D, the embedding dimension."""
        return self.store.dim

    @property
    def split(self) -> str:
        return str(self.attrs.get("split", ""))

    @property
    def sequences(self) -> list[str]:
        return list(self.attrs.get("sequences", []))

    def copies(self) -> np.ndarray:
        """(N,) int16 every sample's copy number (0: the original)."""
        return self.store.copies()

    def originals(self) -> np.ndarray:
        """(K,) int64 the ids of the original (un-augmented) samples, in order."""
        return np.flatnonzero(self.copies() == 0)

    # ---- samples ---------------------------------------------------------------------------

    def __getitem__(self, i: int) -> Sample:
        if not isinstance(i, int | np.integer) or isinstance(i, bool):
            raise TypeError(f"a sample index is an int, not {type(i).__name__}")
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} of a dataset of {len(self)}")
        i = int(i) % len(self)
        present, future = self.store.raw_maps(i)
        info = self.store.sample_info(i)
        seen_x, seen_xs = observed(present), observed(future)
        return Sample(
            index=i,
            present=present,
            future=future,
            mask_all=seen_xs,
            mask_unobs=seen_xs & ~seen_x,
            pose=info["pose"],
            sequence=info["sequence"],
            frame=info["frame"],
            copy=info["copy"],
            augmentation=info["augmentation"],
        )

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def embedding(self, stored: np.ndarray) -> np.ndarray:
        """A stored map (H, W, C|D) as (H, W, D) float32 cell embeddings: normalise(counts @ E)
        for counts, the stored unit vectors otherwise; zero where unobserved."""
        if self.mode == "counts":
            return counts_to_embedding(stored, self.embedding_table)
        return np.asarray(stored, np.float32)

    def __repr__(self) -> str:
        return (
            f"DatasetReader({str(self.path)!r}: {len(self)} samples, split {self.split!r}, "
            f"{self.grid_size}x{self.grid_size} at {self.resolution_m} m, {self.mode}, "
            f"C={len(self.class_names)}, D={self.dim})"
        )


def open_dataset(path: str | Path) -> DatasetReader:
    """Open the dataset at `path` (a `bev/<split>.zarr` folder); `BevbuildError` when it is
    missing, foreign or damaged."""
    return DatasetReader(path)
