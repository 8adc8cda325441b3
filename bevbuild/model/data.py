"""The training data: the model's view of the public torch Dataset (`bevbuild.TorchDataset`,
the maps alone), the checks that it fits a config, the class weights counted on it, and the
order it is read in.

The store format itself (torch-free) is `bevbuild/dataset.py`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from ..dataset import open_dataset
from ..errors import BevbuildError
from ..hashing import short_hash
from ..torch_dataset import TorchDataset
from .config import ModelConfig
from .device import one_thread_worker


class BevDataset(TorchDataset):
    """The training data: `ds[i] -> (present, future)` float32 of `bevbuild.TorchDataset`
    (mode "dense": (D, H/f, W/f) embeddings; "counts": (C, H/f, W/f) counts / |counts @ E|),
    the maps alone, since the trainer needs nothing else of a record."""

    def __init__(self, path: str | Path, downsample: int = 1, mode: str = "dense"):
        super().__init__(path, mode=mode, downsample=downsample)

    def __getitem__(self, i: int):
        present, future = self.stored_maps(self.sample_id(i))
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
