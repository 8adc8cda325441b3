"""What `bevbuild benchmark` reads before scoring, checked: the thresholds of the scored
queries (one checked reader, `bevbuild.thresholds_file`), their embeddings in the recipe's
taxonomy, and the evaluation datasets."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import BevbuildError
from .scoring import Queries
from .split import evaluation_splits


@dataclass
class Inputs:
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
