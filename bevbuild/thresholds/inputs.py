"""What fit-thresholds reads, checked before any work: the split's class-count dataset, the
recipe's taxonomy (every query one of its terms, the same classes and embedding model as the
dataset), and per query its embedding and member classes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BevbuildError


@dataclass
class ThresholdInputs:
    path: Path  # the dataset of the split
    store: object  # its reader (bevbuild.dataset)
    taxonomy: object  # bevbuild.taxonomy.Taxonomy
    queries: list[str]
    table: np.ndarray  # (C, D) float32 class embeddings of the dataset
    query_embeddings: np.ndarray  # (Q, D) float32
    members: np.ndarray  # (C, Q) bool: class c is a member of query q


def open_store(path):
    from ..dataset import open_dataset

    return open_dataset(path)


def read_inputs(ws, recipe, split: str, queries: list[str]) -> ThresholdInputs:
    """The dataset of `split` and the taxonomy's view of `queries`; BevbuildError (one line)
    when they cannot be fit."""
    from ..taxonomy import Taxonomy

    if not queries:
        raise BevbuildError("no queries to fit", recipe.source)
    path = ws.dataset(split)
    if not path.exists():
        raise BevbuildError(f"no dataset for split {split!r}; run `bevbuild accumulate`", path)
    store = open_store(path)
    attrs = store.attrs
    if attrs.get("mode") != "counts":
        raise BevbuildError(
            "dataset stores dense embeddings without class labels; fit-thresholds needs per-cell"
            " class counts (a taxonomy-labelled source) to know which cells are members",
            path,
        )
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    for q in queries:
        if not tax.is_term(q):
            raise BevbuildError(
                f"query {q!r} is not a term of taxonomy {tax.name!r}, so no cell has a membership"
                " label for it (see `bevbuild taxonomy show`)",
                tax.path,
            )
    table = np.asarray(store.embedding_table, dtype=np.float32)
    if list(attrs.get("class_names", tax.names)) != tax.names or table.shape[0] != len(tax):
        raise BevbuildError(
            f"dataset classes differ from taxonomy {tax.name!r}; rerun `bevbuild accumulate`", path
        )
    if attrs.get("embedding_model") not in (None, tax.embedding_model):
        raise BevbuildError(
            f"dataset embeddings are from {attrs.get('embedding_model')!r}, the recipe's taxonomy"
            f" from {tax.embedding_model!r}; rerun `bevbuild accumulate`",
            path,
        )
    q_emb = np.stack([tax.query_embedding(q) for q in queries]).astype(np.float32)
    members = np.stack([tax.membership(q) for q in queries], axis=1)  # (C, Q)
    return ThresholdInputs(path, store, tax, queries, table, q_emb, members)
