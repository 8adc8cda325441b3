"""The `bevbuild benchmark` stage: which predictor, which splits, and results.json.

Reads the thresholds (one checked reader), scores one predictor (the workspace's trained
model, `--predictor SPEC` or a `--predictions` store) beside the baselines on every evaluation
split under protocol `bevbuild-benchmark/3`, each draw sequence seeded by the recipe's seed,
times the predictor's sampling, and writes WORKSPACE/reports/<name>/.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

from ..errors import BevbuildError
from . import predictors as P
from .inputs import Inputs, SplitReader, read_inputs, scored_indices, selection
from .report import new_results, record_split, write_report
from .scoring import score_split, split_latency


@dataclass(frozen=True)
class BenchmarkRun:
    """What one benchmark run scores: the recipe, its inputs, the predictor under test, N
    draws per sample and the maps given to the predictor in one call."""

    recipe: object  # recipe.Recipe
    inputs: Inputs
    scored: P.Scored
    samples: int
    batch_size: int


@dataclass
class SplitScore:
    """What a split contributes to results.json and the figures."""

    indices: list[int]  # the scored samples
    downsample: int  # of the predictor under test
    summary: dict  # {method: summary}
    examples: list[dict]  # dense maps of the first samples, for figures
    absent: dict  # {mask: queries with no ground-truth member}
    selection: str = "evenly spaced"  # how the samples were picked (inputs.selection)


def benchmark(
    ws,
    recipe,
    *,
    samples: int | None = None,
    model: str | None = None,
    predictor: str | object | None = None,
    predictions: str | Path | None = None,
    progress: bool = True,
    device: str = "auto",
    splits: list[str] | None = None,
    name: str | None = None,
    report: bool = True,
    batch_size: int | None = None,
) -> dict:
    """Score one predictor and the baselines on every evaluation split, or on `splits`;
    write ws.report(<name>) unless `report` is False, and return results.json.

    `predictor` is a spec (`--predictor`) or a predictor object, scored as `name` (default
    its class's name)."""
    from ..progress import bar as progress_bar

    cfg = recipe.benchmark
    samples = int(samples or cfg.samples)
    if samples < 1:
        raise BevbuildError("--samples must be at least 1")
    batch_size = int(batch_size or cfg.batch_size)
    if batch_size < 1:
        raise BevbuildError("--batch-size must be at least 1")
    inputs = read_inputs(ws, recipe, list(cfg.queries))
    scored = P.choose(ws, recipe, model=model, predictor=predictor, predictions=predictions,
                      device=device, name=name)  # fmt: skip
    if splits is not None:
        inputs = replace(inputs, splits=chosen_splits(inputs.splits, splits))
    if scored.store is not None:  # a store is scored on the evaluation splits it holds
        inputs = replace(inputs, splits=scored.store.scored_splits(inputs.splits))
    run = BenchmarkRun(recipe, inputs, scored, samples, batch_size)
    results = new_results(run)
    figures: dict[str, list[dict]] = {}
    table = None
    with progress_bar(progress, transient=True) as bar:
        for split, path in inputs.splits.items():
            reader = SplitReader(path)
            score = evaluate_split(run, split, reader, bar)
            record_split(results, split, reader, score)
            figures[split] = score.examples
            table = reader.embedding_table
    if report:
        unconditional = unconditional_maps(scored, cfg, recipe.seed)
        folder = ws.report(P.report_name(scored.name))
        write_report(folder, run, results, figures, table, unconditional)
    return results


def chosen_splits(available: dict[str, Path], names: list[str]) -> dict[str, Path]:
    """The evaluation splits of `available` named in `names`, in the recipe's order."""
    if isinstance(names, str):
        names = [names]
    unknown = [s for s in names if s not in available]
    if unknown or not names:
        raise BevbuildError(
            f"split {unknown[0] if unknown else ''!r} is not an evaluation split of the recipe"
            f" ({', '.join(available)})"
        )
    return {s: path for s, path in available.items() if s in names}


def evaluate_split(run: BenchmarkRun, split: str, reader: SplitReader, bar) -> SplitScore:
    """Score the predictor under test and the baselines on the samples of `reader` the
    benchmark scores (`inputs.scored_indices`), the predictor given `run.batch_size` maps a
    call; time the predictor's sampling when it is an object."""
    recipe, scored, samples = run.recipe, run.scored, run.samples
    cfg, seed = recipe.benchmark, recipe.seed
    indices = scored_indices(split, reader, recipe)
    method = P.scored_method(scored, split, reader, samples, indices)
    methods = [method] + [
        P.predictor_method(b, P.baseline(b, seed, reader.embedding_table))
        for b in P.BASELINES
        if b != scored.name
    ]
    if reader.odometry_fallback:
        warn_fallback(split, reader.odometry_fallback)
    torch.manual_seed(seed)
    summary, examples, absent = score_split(
        reader,
        methods,
        run.inputs.queries,
        samples,
        indices,
        device=scored.device,
        keep=cfg.figures,
        progress_bar=bar,
        description=f"benchmark {split}",
        batch_size=run.batch_size,
    )
    if scored.predictor is not None:
        latency = split_latency(
            scored.predictor, reader, indices, method.downsample, samples, scored.device
        )
        if latency is not None:
            summary[scored.name]["latency"] = latency
            summary[scored.name]["seconds_per_sample"] = latency["batched_per_map"]
    return SplitScore(
        indices, method.downsample, summary, examples, absent, selection(split, recipe)
    )


def warn_fallback(split: str, sequences: list[str]) -> None:
    from ..progress import warn

    warn(
        f"split {split!r}: odometry fell back to ground-truth poses for {', '.join(sequences)}"
        " (dataset attribute odometry_fallback); its x and x* are not built from estimated poses"
    )


def unconditional_maps(scored: P.Scored, cfg, seed: int) -> torch.Tensor | None:
    """8 maps from the predictor's prior at temperature 0.8 (its optional `unconditional`),
    for the report's Figure 6 when it has figures; else None."""
    if not cfg.figures or scored.predictor is None:
        return None
    torch.manual_seed(seed)
    return P.unconditional_of(scored.predictor, scored.name, 8, 0.8)
