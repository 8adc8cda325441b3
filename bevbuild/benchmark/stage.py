"""The `bevbuild benchmark` stage: which predictor, which splits, and results.json.

Reads the thresholds (one checked reader), scores one predictor (the workspace's trained
model, `--predictor SPEC` or a `--predictions` store) beside the baselines on every evaluation
split under protocol `bevbuild-benchmark/2`, and writes WORKSPACE/reports/<name>/.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import BevbuildError
from .evaluation import evaluate_split, unconditional_maps
from .inputs import read_inputs
from .predictors import report_name
from .report import write_report
from .results import new_results, record_split
from .scored import choose
from .split import SplitReader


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
    from ..progress import bar as progress_bar

    cfg = recipe.benchmark
    samples = int(samples or cfg.samples)
    if samples < 1:
        raise BevbuildError("--samples must be at least 1")
    inputs = read_inputs(ws, recipe, list(cfg.queries))
    scored = choose(ws, recipe, model=model, predictor=predictor, predictions=predictions,
                    device=device)  # fmt: skip
    if scored.store is not None:  # a store is scored on the evaluation splits it holds
        inputs.splits = scored.store.scored_splits(inputs.splits)
    results = new_results(recipe, samples, scored, inputs)
    figures: dict[str, list[dict]] = {}
    table = None
    with progress_bar(progress, transient=True) as bar:
        for split, path in inputs.splits.items():
            reader = SplitReader(path)
            score = evaluate_split(split, reader, scored, inputs, samples, recipe, bar)
            record_split(results, split, reader, score)
            figures[split] = score.examples
            table = reader.embedding_table
    unconditional = unconditional_maps(scored, cfg, recipe.seed)
    report = ws.report(report_name(scored.name))
    write_report(report, recipe, results, inputs, figures, table, unconditional)
    return results
