"""The benchmark from Python (docs/api.md): `evaluate` scores a predictor object as
`bevbuild benchmark` scores a spec (the same stage, the same results.json), `Results` holds
what it returns, and `BestOfNMIoU` is the protocol's best-of-n pooled IoU as a metric with
`update` and `compute` for a validation loop.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import BevbuildError


def _recipe(pipeline):
    from .recipe import Recipe, load_recipe

    return pipeline if isinstance(pipeline, Recipe) else load_recipe(pipeline)


def _workspace(workspace):
    from .workspace import Workspace

    return workspace if isinstance(workspace, Workspace) else Workspace(Path(workspace))


def evaluate(
    predictor,
    workspace: str | Path = "workspace",
    *,
    pipeline: str | Path | Any = "quickstart",
    splits: str | Sequence[str] | None = None,
    samples: int | None = None,
    name: str | None = None,
    device: str = "auto",
    progress: bool = False,
    batch_size: int | None = None,
) -> Results:
    """Score `predictor` beside the baselines on the workspace's evaluation splits.

    Args:
        predictor: an object with `sample(x, n)` (docs/benchmarking-your-model.md), or a class
            or factory returning one; a spec string (`"nearest"`, `"module:attr"`) as the CLI's
            `--predictor`.
        workspace: the folder `bevbuild run` built (datasets and thresholds.json).
        pipeline: the recipe the workspace was built with: a shipped name, a TOML path or a
            `bevbuild.recipe.Recipe`.
        splits: the evaluation splits to score (default: every one of the recipe).
        samples: N, the draws per sample (default the recipe's `[benchmark] samples`).
        name: the method's name in the results (default the class's name).
        batch_size: maps given to `sample` in one call (default `[benchmark] batch_size`).

    Nothing is written to the workspace: `Results.save(dir)` writes results.json and table.md.
    """
    from .benchmark.stage import benchmark

    results = benchmark(
        _workspace(workspace),
        _recipe(pipeline),
        samples=samples,
        predictor=predictor,
        splits=None if splits is None else ([splits] if isinstance(splits, str) else list(splits)),
        name=name,
        device=device,
        progress=progress,
        report=False,
        batch_size=batch_size,
    )
    return Results(results)


class Results:
    """What a benchmark scored: results.json as a dict (`to_dict`), its table (`table`), and
    `save(dir)`. docs/metrics.md says what every field means."""

    def __init__(self, results: dict):
        self._results = results

    @classmethod
    def load(cls, path: str | Path) -> Results:
        """The results.json at `path` (a file, or a report folder holding one)."""
        path = Path(path)
        path = path / "results.json" if path.is_dir() else path
        try:
            return cls(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            raise BevbuildError(f"cannot read results ({exc})", path) from None

    def to_dict(self) -> dict:
        """results.json, a copy."""
        return copy.deepcopy(self._results)

    @property
    def model(self) -> str:
        """The name the predictor under test was scored as."""
        return self._results["model"]

    @property
    def splits(self) -> list[str]:
        return list(self._results["splits"])

    @property
    def n_values(self) -> list[int]:
        return list(self._results["n_values"])

    def miou(
        self, split: str, method: str | None = None, mask: str = "all", n: int = 1
    ) -> float | None:
        """mIoU in percent of `method` (default the predictor under test) on `split`, mask
        "all" or "unobs", best of `n`; None where no query is scored."""
        if split not in self._results["splits"]:
            raise KeyError(f"no split {split!r} (scored: {', '.join(self.splits)})")
        methods = self._results["splits"][split]["methods"]
        method = method or self.model
        if method not in methods:
            raise KeyError(f"no method {method!r} (scored: {', '.join(methods)})")
        if n not in self.n_values:
            raise KeyError(f"n = {n} was not scored (n values: {self.n_values})")
        return methods[method]["miou"][mask][self.n_values.index(n)]

    def table(self) -> str:
        """The markdown table `bevbuild benchmark` writes as table.md."""
        from .benchmark.report import markdown_table

        return markdown_table(self._results)

    def save(self, directory: str | Path) -> Path:
        """Write results.json (strict JSON) and table.md into `directory`, atomically (an
        existing folder is replaced once both are written)."""
        from .atomic import atomic_dir, write_text

        directory = Path(directory)
        with atomic_dir(directory) as tmp:
            text = json.dumps(self._results, indent=2, allow_nan=False) + "\n"
            write_text(tmp / "results.json", text)
            write_text(tmp / "table.md", self.table())
        return directory

    def _repr_markdown_(self) -> str:
        return self.table()

    def __repr__(self) -> str:
        parts = []
        for split in self.splits:
            v = self.miou(split)
            parts.append(f"{split}: mIoU {'n/a' if v is None else f'{v:.2f}'}")
        return f"Results({self.model!r}, n = {self.n_values[-1]}; {', '.join(parts)})"


class BestOfNMIoU:
    """The benchmark's best-of-n pooled IoU (protocol 2, docs/metrics.md) for a validation loop.

    `update(draws, present, future)` takes a batch: draws (B, N, D, H, W) of any float dtype
    (normalised per cell here), x and x* (B, D, H, W) as `bevbuild.TorchDataset` gives them in
    mode "dense". The masks All (observed in x*) and Unobs. (observed in x*, not in x) and the
    memberships cos(·, e_q) > τ_q are formed as the benchmark forms them; only per-sample counts
    are kept (the selection of a draw needs the whole split's present queries). `compute()`
    returns {"iou": {mask: (Q, len(n_values))}, "miou": {mask: (len(n_values),)}} float64
    tensors in [0, 1], NaN for a query absent on the mask. One draw per sample (N = 1) is the
    best of every n, as a deterministic predictor's.

    Args:
        query_embeddings: (Q, D) unit embeddings of the queries.
        thresholds: (Q,) τ per query.
        n_values: the n of best-of-n (default 1; `bevbuild.metrics.best_of_n_values(N)` gives
            the benchmark's 1, 2, 4, ..., N).
        queries: the queries' names, for `compute_named`.
    """

    def __init__(self, query_embeddings, thresholds, n_values: Sequence[int] = (1,), queries=None):
        import torch

        self.embeddings = torch.as_tensor(query_embeddings, dtype=torch.float32)
        self.thresholds = torch.as_tensor(thresholds, dtype=torch.float32)
        if self.embeddings.ndim != 2 or self.thresholds.shape != (len(self.embeddings),):
            raise ValueError("query_embeddings must be (Q, D) and thresholds (Q,)")
        self.n_values = [int(n) for n in n_values]
        self.queries = list(queries) if queries is not None else None
        self.reset()

    @classmethod
    def from_workspace(
        cls,
        workspace: str | Path = "workspace",
        *,
        pipeline: str | Path | Any = "quickstart",
        queries: Sequence[str] | None = None,
        n_values: Sequence[int] = (1,),
    ) -> BestOfNMIoU:
        """The benchmark's queries (default the recipe's `[benchmark] queries`), their
        embeddings in the recipe's taxonomy and τ from the workspace's thresholds.json."""
        import numpy as np

        from .taxonomy import Taxonomy
        from .thresholds_file import read_thresholds

        ws, recipe = _workspace(workspace), _recipe(pipeline)
        names = list(queries or recipe.benchmark.queries)
        thresholds = read_thresholds(ws.thresholds)
        missing = [q for q in names if thresholds.tau(q) is None]
        if missing:
            raise BevbuildError(f"no threshold for {', '.join(map(repr, missing))}", ws.thresholds)
        tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
        emb = np.stack([tax.query_embedding(q) for q in names]).astype(np.float32)
        return cls(emb, [thresholds.tau(q) for q in names], n_values, names)

    def reset(self) -> None:
        from .metrics import BestOfNIoU

        self._iou = BestOfNIoU(self.n_values, len(self.embeddings))

    def update(self, draws, present, future) -> None:
        import torch

        from .metrics import MASKS

        if draws.ndim != 5 or present.ndim != 4 or future.shape != present.shape:
            raise ValueError("draws must be (B, N, D, H, W), present and future (B, D, H, W)")
        emb = self.embeddings.to(future.device)
        tau = self.thresholds.to(future.device)[None, :, None, None]
        seen = (future != 0).any(dim=1)
        masks = {"all": seen, "unobs": seen & ~(present != 0).any(dim=1)}
        target = torch.einsum("bdhw,qd->bqhw", future.float(), emb) > tau
        unit = torch.nn.functional.normalize(draws.float(), dim=2)
        pred = torch.einsum("bndhw,qd->bnqhw", unit, emb) > tau[:, None]
        self._iou.update(pred, target, {m: masks[m] for m in MASKS})

    def compute(self) -> dict:
        from .metrics import mean_iou

        table = self._iou.compute()
        return {"iou": table, "miou": {m: mean_iou(t) for m, t in table.items()}}

    def compute_named(self) -> dict:
        """`compute` as results.json writes it: {"miou": {mask: [percent per n]}, "iou":
        {query: {mask: [percent per n]}}}, None for NaN."""
        out = self.compute()
        names = self.queries or [str(q) for q in range(len(self.embeddings))]

        def percent(values) -> list[float | None]:
            return [None if math.isnan(v) else round(100.0 * v, 4) for v in values.tolist()]

        return {
            "miou": {m: percent(v) for m, v in out["miou"].items()},
            "iou": {
                q: {m: percent(t[k]) for m, t in out["iou"].items()} for k, q in enumerate(names)
            },
        }
