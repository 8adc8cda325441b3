"""The training data: a torch Dataset over a `bevbuild-bev/1` store, the checks that it fits
a config, the class weights counted on it, and the order it is read in.

The store format itself (torch-free) is `bevbuild/dataset.py`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..cell_embedding import counts_to_embedding, gram, l2_normalise, normalised_counts
from ..dataset import MODES, BevStore, downsample_sum, open_dataset
from ..errors import BevbuildError
from ..hashing import short_hash
from .config import ModelConfig
from .device import one_thread_worker


class BevDataset(Dataset):
    """A torch Dataset over a `bevbuild-bev/1` store: `ds[i] -> (present, future)` float32.

    - mode "dense": (D, H/f, W/f) = normalise(counts @ E) per cell, zero where unobserved.
    - mode "counts": (C, H/f, W/f) = counts / |counts @ E| per cell (zero where
      unobserved), so einsum("chw,cd->dhw", x, E) is the dense map exactly.
    - downsample f: counts (or embeddings, for a dense store) summed over f x f blocks
      before normalising.
    The store is opened lazily in each process, so DataLoader workers can fork or spawn.
    `stored_maps(i)` and `convert(m)` are the two halves of `ds[i]` (reading, and the
    per-cell conversion of one map).
    """

    def __init__(self, path: str | Path, downsample: int = 1, mode: str = "dense"):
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
        self._len = len(store)
        self._store: BevStore | None = None

    def __len__(self) -> int:
        return self._len

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_store"] = None
        return state

    def stored_maps(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(present, future) of sample i as float32 (H/f, W/f, K), summed over f x f blocks."""
        if self._store is None:
            self._store = open_dataset(self.path)
        store = self._store
        raw = store.raw_maps(i)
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

    def __getitem__(self, i: int):
        if not -self._len <= i < self._len:
            raise IndexError(i)
        present, future = self.stored_maps(int(i))
        return (
            torch.from_numpy(self.convert(present)),
            torch.from_numpy(self.convert(future)),
        )


def open_training_dataset(path: Path, downsample: int):
    """`BevDataset` over the store at `path` in its stored mode (counts or dense)."""
    path = Path(path)
    if not path.exists():
        raise BevbuildError("no training dataset; run `bevbuild accumulate` first", path)
    store = open_dataset(path)
    mode = "counts" if store.attrs.get("mode") == "counts" else "dense"
    return BevDataset(path, downsample=downsample, mode=mode)


def check_dataset(cfg: ModelConfig, dataset, path: Path | str, downsample: int) -> None:
    """One-line errors for a dataset the config cannot train on."""
    if len(dataset) == 0:
        raise BevbuildError("the training dataset has no samples", path)
    if int(dataset.dim) != cfg.dim:
        raise BevbuildError(
            f"dataset embeddings are {dataset.dim}-d but model config {cfg.name!r} is"
            f" {cfg.dim}-d; pick a config of this D (--model-config, [model] config)",
            path,
        )
    grid = int(dataset.grid_size)
    if grid != cfg.image_size:
        hint = ""
        full = grid * downsample
        if full % cfg.image_size == 0:
            hint = f"; set [train] downsample = {full // cfg.image_size}"
        raise BevbuildError(
            f"dataset grid is {grid}x{grid} (downsample {downsample}) but model config"
            f" {cfg.name!r} reads {cfg.image_size}x{cfg.image_size}{hint}",
            path,
        )


def dataset_fingerprint(path: Path, dataset) -> str:
    """A short hash of what the training dataset is: its recipe hash, size and shape."""
    attrs = dict(getattr(dataset, "attrs", {}) or {})
    blob = json.dumps(
        [attrs.get("recipe_hash"), attrs.get("version"), len(dataset), dataset.grid_size,
         dataset.dim, dataset.mode],
        default=str,
    )  # fmt: skip
    return short_hash(blob)


def dataset_source(path: Path, downsample: int, dataset) -> dict:
    """Where the training data came from, for model.json's `dataset`: path, downsampling,
    fingerprint, and the store's recipe hash and embedding model."""
    attrs = getattr(dataset, "attrs", {}) or {}
    return {
        "path": str(path),
        "downsample": downsample,
        "hash": dataset_fingerprint(path, dataset),
        "recipe_hash": attrs.get("recipe_hash"),
        "embedding_model": attrs.get("embedding_model"),
    }


def dataset_summary(dataset, extra: dict | None = None) -> dict:
    """What a checkpoint records of the data it was trained on (a resume must match it)."""
    return {
        "dim": int(dataset.dim),
        "grid_size": int(dataset.grid_size),
        "input_mode": dataset.mode,
        "num_classes": int(dataset.num_classes),
        "samples": len(dataset),
        **(extra or {}),
    }


CLASS_FREQUENCY_SAMPLES = 256  # evenly spaced x* maps the class frequencies are counted on


def dataset_class_weights(dataset, power: float) -> torch.Tensor:
    """(C,) `class_balance` weights from the class frequencies of the observed cells of x*
    over up to CLASS_FREQUENCY_SAMPLES evenly spaced training samples."""
    from .loss import balanced_class_weights, class_frequencies

    if dataset.mode != "counts":
        raise BevbuildError("class_balance needs a counts dataset (class labels per cell)")
    n = len(dataset)
    picks = np.unique(np.linspace(0, n - 1, min(n, CLASS_FREQUENCY_SAMPLES)).round().astype(int))
    freq = sum(class_frequencies(dataset[int(i)][1][None]) for i in picks) / len(picks)
    return balanced_class_weights(freq, power)


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The sample order of one epoch: a permutation fixed by (seed, epoch)."""
    return np.random.default_rng([seed, epoch, 0x7EA1]).permutation(n)


class StepBatches(torch.utils.data.Sampler):
    """Index batches for steps `start`, `start + 1`, ... (endless). Step s takes positions
    s·B ... s·B + B - 1 of the concatenated epoch orders, so the batch of any step is known
    without replaying the ones before it.

    With `shards` > 1 (DDP) this is shard `shard`'s part of each step's batch of B: its
    B / shards consecutive rows, so the shards together read exactly the batch of B."""

    def __init__(
        self, n: int, batch_size: int, seed: int, start: int = 0, shard: int = 0, shards: int = 1
    ):
        if batch_size % shards:
            raise ValueError(f"batch size {batch_size} is not a multiple of {shards} shards")
        self.n, self.batch_size, self.seed, self.start = n, batch_size, seed, start
        self.shard, self.shards = shard, shards

    def global_batch(self, step: int) -> list[int]:
        out, pos = [], step * self.batch_size
        while len(out) < self.batch_size:
            epoch, offset = divmod(pos, self.n)
            order = epoch_order(self.n, self.seed, epoch)
            take = min(self.batch_size - len(out), self.n - offset)
            out += order[offset : offset + take].tolist()
            pos += take
        return out

    def batch(self, step: int) -> list[int]:
        size = self.batch_size // self.shards
        return self.global_batch(step)[self.shard * size : (self.shard + 1) * size]

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start
        while True:
            yield self.batch(step)
            step += 1


def step_loader(dataset, sampler: StepBatches, workers: int, dev: torch.device, seed: int):
    """The DataLoader of the steps' batches; its workers (if any) run one thread each."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=workers,
        pin_memory=dev.type == "cuda",
        generator=torch.Generator().manual_seed(seed),  # keeps the global RNG untouched
        worker_init_fn=one_thread_worker if workers else None,
    )
