"""The `bevbuild benchmark` stage: which predictor, which splits, and results.json.

Reads the thresholds (one checked reader), scores one predictor (the workspace's trained
model, `--predictor SPEC` or a `--predictions` store) beside the baselines on every evaluation
split under protocol `bevbuild-benchmark/2`, and writes WORKSPACE/reports/<name>/.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import BevbuildError
from . import predictors as P
from .scoring import Method, Queries, predictor_method, sampling_latency, score_split
from .split import SplitReader, evaluation_splits, evenly_spaced

PROTOCOL = "bevbuild-benchmark/2"
LATENCY_MAPS = 2  # samples whose sampling is timed per split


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


@dataclass
class Scored:
    """The predictor under test: its name, the object (None for a store), what results.json
    records of it, and the device its maps live on."""

    name: str
    predictor: object | None
    description: dict
    device: torch.device
    store: object | None = None


def _workspace_model(ws, recipe, model: str | None, device: str) -> Scored:
    from ..model.checkpoint import checkpoint_path
    from ..model.predictor import HVAEPredictor, load_predictor

    name = model or recipe.model.name
    model_dir = ws.model(name)
    if not checkpoint_path(model_dir).is_file():
        raise BevbuildError(f"no trained model {name!r}; run `bevbuild train`", model_dir)
    predictor = HVAEPredictor(load_predictor(model_dir, device=device))
    desc = P.describe(predictor, name)
    return Scored(name, predictor, desc, torch.device(predictor.device))


def choose(ws, recipe, *, model=None, predictor=None, predictions=None, device="auto") -> Scored:
    """The predictor `benchmark` scores: a store, a spec, or the workspace's model."""
    spec = predictor or recipe.benchmark.predictor
    if predictions is not None:
        if predictor is not None:
            raise BevbuildError("give --predictor or --predictions, not both")
        from .predictions import StoredPredictions

        store = StoredPredictions(predictions)
        desc = {"name": store.name, "predictions": str(Path(predictions).resolve())}
        if isinstance(store.attrs.get("identity"), dict):
            desc["identity"] = store.attrs["identity"]
        return Scored(store.name, None, desc, torch.device("cpu"), store)
    if spec is None:
        return _workspace_model(ws, recipe, model, device)
    obj = P.resolve_predictor(spec)
    return Scored(spec, obj, P.describe(obj, spec), P.device_of(obj))


def _check_fits(scored: Scored, reader: SplitReader, f: int) -> None:
    """A predictor that states its `dim` or `grid_size` is checked before any draw."""
    dim = getattr(scored.predictor, "dim", None)
    grid = getattr(scored.predictor, "grid_size", None)
    if isinstance(dim, int) and dim != reader.dim:
        raise BevbuildError(
            f"dataset embeddings are {reader.dim}-d, predictor {scored.name!r} reads {dim}-d",
            reader.path,
        )
    if isinstance(grid, int) and grid * f != reader.grid_size:
        raise BevbuildError(
            f"dataset grid is {reader.grid_size // f} after downsampling, the model's {grid};"
            " train a model on this recipe's datasets (`bevbuild train`)",
            reader.path,
        )


def _warn_fallback(split: str, sequences: list[str]) -> None:
    from ..progress import warn

    warn(
        f"split {split!r}: odometry fell back to ground-truth poses for {', '.join(sequences)}"
        " (dataset attribute odometry_fallback); its x and x* are not built from estimated poses"
    )


def benchmark(
    ws,
    recipe,
    *,
    samples: int | None = None,
    model: str | None = None,
    predictor: str | None = None,
    predictions: str | Path | None = None,
    progress: bool = True,
    device: str = "auto",
) -> dict:
    """Score one predictor and the baselines on every evaluation split (protocol 2); write
    ws.report(<name>) and return results.json."""
    from .. import __version__
    from ..progress import bar as progress_bar
    from .report import write_report

    cfg = recipe.benchmark
    samples = int(samples or cfg.samples)
    if samples < 1:
        raise BevbuildError("--samples must be at least 1")
    inputs = read_inputs(ws, recipe, list(cfg.queries))
    scored = choose(ws, recipe, model=model, predictor=predictor, predictions=predictions,
                    device=device)  # fmt: skip
    if scored.store is not None:  # a store is scored on the evaluation splits it holds
        inputs.splits = scored.store.scored_splits(inputs.splits)
    dev = scored.device
    from ..metrics import best_of_n_values

    results: dict = {
        "protocol": PROTOCOL,
        "version": __version__,
        "recipe_hash": recipe.section_hash(),
        "samples": samples,
        "n_values": best_of_n_values(samples),
        "model": scored.name,
        "predictor": scored.description,
        "queries": inputs.queries.names,
        "thresholds": {q: inputs.thresholds.tau(q) for q in inputs.queries.names},
        "downsample": scored.description.get("downsample", 1),
        "device": str(dev),
        "hashes": {
            "model": (scored.description.get("identity") or {}).get("checkpoint_hash"),
            "thresholds": inputs.thresholds_hash,
            "datasets": {},
        },
        "odometry_fallback": {},
        "splits": {},
    }
    figures: dict[str, list[dict]] = {}
    table = None
    bar = progress_bar(progress, transient=True)
    with bar:
        for split, path in inputs.splits.items():
            reader = SplitReader(path)
            indices = evenly_spaced(len(reader), cfg.max_samples)
            method = _method(scored, split, reader, samples, indices)
            results["downsample"] = method.downsample
            methods = [method] + [
                predictor_method(b, P.baseline(b)) for b in P.BASELINES if b != scored.name
            ]
            if reader.odometry_fallback:
                _warn_fallback(split, reader.odometry_fallback)
            torch.manual_seed(recipe.seed)
            summary, examples, absent = score_split(
                reader,
                methods,
                inputs.queries,
                samples,
                indices,
                device=dev,
                keep=cfg.figures,
                progress_bar=bar,
                description=f"benchmark {split}",
            )
            if scored.predictor is not None:
                xs = [
                    reader.sample(i, [method.downsample], dev)[2][method.downsample]
                    for i in indices[:LATENCY_MAPS]
                ]
                latency = sampling_latency(scored.predictor, xs, samples, dev)
                if latency is not None:
                    summary[scored.name]["latency"] = latency
                    summary[scored.name]["seconds_per_sample"] = latency["batched_per_map"]
            results["splits"][split] = {
                "samples": len(indices),
                "dataset_samples": len(reader),
                "absent": absent,
                "odometry_fallback": reader.odometry_fallback,
                "methods": summary,
            }
            results["odometry_fallback"][split] = reader.odometry_fallback
            results["hashes"]["datasets"][split] = {
                "content_hash": reader.content_hash,
                "recipe_hash": reader.attrs.get("recipe_hash"),
                "samples": len(reader),
            }
            figures[split] = examples
            table = reader.embedding_table
    unconditional = None
    draw_prior = getattr(scored.predictor, "unconditional", None)
    if cfg.figures and callable(draw_prior):
        torch.manual_seed(recipe.seed)
        unconditional = draw_prior(8, 0.8).cpu()
    report = ws.report(P.report_name(scored.name))
    write_report(report, recipe, results, inputs, figures, table, unconditional)
    return results


def _method(scored: Scored, split: str, reader: SplitReader, samples: int, indices) -> Method:
    if scored.store is not None:
        problems = scored.store.problems(split, reader, indices)
        if problems:
            raise BevbuildError(problems[0].split(": ", 1)[1], scored.store.path)
        return scored.store.method(split, samples, reader.grid_size)
    method = predictor_method(scored.name, scored.predictor)
    reader.check_downsample(method.downsample, scored.name)
    _check_fits(scored, reader, method.downsample)
    return method
