"""What `bevbuild benchmark` reads, checked: the thresholds of the scored queries (one checked
reader, `bevbuild.thresholds_file`) and their embeddings in the recipe's taxonomy; the
evaluation splits, which of their samples are scored, and each sample as the benchmark reads it
(`SplitReader`: x and x* at the dataset's resolution, x pooled for each predictor's
`downsample`, and the split's content hash, `bevbuild.content`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..cell_embedding import counts_to_embedding
from ..errors import BevbuildError


@dataclass(frozen=True)
class Queries:
    """The scored queries: their names, thresholds τ and unit embeddings."""

    names: list[str]
    tau: torch.Tensor  # (Q,)
    embeddings: torch.Tensor  # (Q, D) unit


@dataclass(frozen=True)
class Inputs:
    """What a benchmark run scores against: the thresholds, the queries, the evaluation
    datasets (split -> path) and the hash of thresholds.json."""

    thresholds: object  # thresholds_file.Thresholds
    queries: Queries
    splits: dict[str, Path]
    thresholds_hash: str


def read_inputs(ws, recipe, queries: list[str]) -> Inputs:
    """Thresholds and query embeddings of the scored queries, and the evaluation datasets."""
    from ..taxonomy import Taxonomy
    from ..thresholds_file import read_thresholds, thresholds_hash

    thresholds = read_thresholds(ws.thresholds)
    missing = [q for q in queries if thresholds.tau(q) is None]
    unfit = [q for q in missing if q in thresholds.skipped]
    if unfit:
        q = unfit[0]
        raise BevbuildError(
            f"no threshold for {q!r}: fit-thresholds found {thresholds.skipped[q]}; benchmark"
            " other queries ([benchmark] queries) or build a dataset that has them",
            ws.thresholds,
        )
    if missing:
        raise BevbuildError(
            f"no threshold for {', '.join(map(repr, missing))}; run `bevbuild fit-thresholds"
            f' --queries "{",".join(queries)}"`',
            ws.thresholds,
        )
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    if thresholds.embedding_model not in (None, tax.embedding_model):
        raise BevbuildError(
            f"thresholds were fit on {thresholds.embedding_model!r} embeddings, the recipe's"
            f" taxonomy uses {tax.embedding_model!r}; rerun `bevbuild fit-thresholds`",
            ws.thresholds,
        )
    names = evaluation_splits(recipe)
    if not names:
        raise BevbuildError("the recipe has no evaluation split (a split other than train)")
    splits = {}
    for name in names:
        path = ws.dataset(name)
        if not path.exists():
            raise BevbuildError(f"no dataset for split {name!r}; run `bevbuild accumulate`", path)
        splits[name] = path
    tau = torch.tensor([thresholds.tau(q) for q in queries], dtype=torch.float32)
    emb = torch.from_numpy(np.stack([tax.query_embedding(q) for q in queries]).astype(np.float32))
    return Inputs(
        thresholds, Queries(list(queries), tau, emb), splits, thresholds_hash(ws.thresholds)
    )


def evaluation_splits(recipe) -> list[str]:
    """The splits `benchmark` scores (`Recipe.benchmark_splits`)."""
    return recipe.benchmark_splits()


def evenly_spaced(n: int, limit: int | None) -> list[int]:
    """All of range(n), or `limit` indices spread evenly over it (first and last included)."""
    if limit is None or limit >= n:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, limit)})


def selection(split: str, recipe) -> str:
    """How `scored_indices` picks a split's samples, as results.json and table.md say it."""
    if split == "train" and recipe.benchmark.train_samples:
        return "random originals"
    return "evenly spaced"


def scored_indices(split: str, reader: SplitReader, recipe) -> list[int]:
    """The samples the benchmark scores of a split: on `train` with `[benchmark]
    train_samples` set, that many of its original (copy 0, un-augmented) samples drawn at
    random with the recipe's seed, in dataset order; else `evenly_spaced` over the split
    (`[benchmark] max_samples`)."""
    cfg = recipe.benchmark
    if selection(split, recipe) == "evenly spaced":
        return evenly_spaced(len(reader), cfg.max_samples)
    originals = np.flatnonzero(reader.copies() == 0)
    if len(originals) == 0:
        raise BevbuildError("the training split holds no original (copy 0) sample", reader.path)
    rng = np.random.default_rng([recipe.seed, 3])  # its own stream: scoring draws use the seed
    k = min(cfg.train_samples, len(originals))
    return sorted(int(i) for i in rng.choice(originals, size=k, replace=False))


class SplitReader:
    """`sample(i, factors, device)` -> x, x* (1, D, H, W) and {f: x pooled by f}.

    Each sample's stored maps are read once and converted with torch. Pooling is the
    dataset's own (as `BevDataset(downsample=f)`): class counts (or embeddings, for a dense
    store) summed over f x f blocks, then normalised; a pooled cell is observed when any of
    its cells is."""

    def __init__(self, path: str | Path):
        from ..dataset import open_dataset

        self.path = Path(path)
        self.store = open_dataset(self.path)
        self.attrs = dict(self.store.attrs)
        self.dim = self.store.dim
        self.grid_size = self.store.grid_size
        self.counts = self.store.mode == "counts"
        table = torch.from_numpy(np.asarray(self.store.embedding_table, np.float32))
        self.embedding_table = table if self.counts else None
        self._hash: str | None = None

    def __len__(self) -> int:
        return len(self.store)

    def copies(self) -> np.ndarray:
        """(S,) the augmented copy number of every sample (0: the original)."""
        return self.store.copies()

    def check_downsample(self, f: int, name: str) -> None:
        if f < 1 or self.grid_size % f:
            raise BevbuildError(
                f"predictor {name!r} has downsample {f}, which does not divide the grid"
                f" size {self.grid_size}",
                self.path,
            )

    def _dense(self, raw: torch.Tensor, f: int = 1) -> torch.Tensor:
        """(H, W, C|D) stored map -> (1, D, H/f, W/f) unit vectors, zero where unobserved."""
        h, w, k = raw.shape
        if f > 1:
            raw = raw.reshape(h // f, f, w // f, f, k).sum(dim=(1, 3))
        if self.counts:
            emb = counts_to_embedding(raw, self.embedding_table)
        else:
            emb = torch.nn.functional.normalize(raw, dim=-1)
        return emb.permute(2, 0, 1)[None]

    def sample(self, i: int, factors, device) -> tuple[torch.Tensor, torch.Tensor, dict]:
        present, future = (
            torch.from_numpy(np.asarray(m, np.float32)).to(device) for m in self.store.raw_maps(i)
        )
        x, xs = self._dense(present).contiguous(), self._dense(future)  # x goes to predictors
        pooled = {f: x if f == 1 else self._dense(present, f).contiguous() for f in factors}
        return x, xs, pooled

    @property
    def odometry_fallback(self) -> list[str]:
        """Sequences whose poses fell back to ground truth (absent attribute: none known)."""
        value = self.attrs.get("odometry_fallback") or []
        return sorted(str(v) for v in value) if isinstance(value, list) else []

    @property
    def content_hash(self) -> str:
        if self._hash is None:
            from ..content import ContentHashes

            self._hash = ContentHashes().of(self.path)  # what `bevbuild run` keys stages by
        return self._hash
