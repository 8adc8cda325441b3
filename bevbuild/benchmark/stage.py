"""The `bevbuild benchmark` stage: which predictor, which splits, and results.json.

Reads the thresholds (one checked reader), scores one predictor (the workspace's trained
model, `--predictor SPEC` or a `--predictions` store) beside the baselines on every evaluation
split under protocol `bevbuild-benchmark/3`, and writes WORKSPACE/reports/<name>/.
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
    predictor: str | object | None = None,
    predictions: str | Path | None = None,
    progress: bool = True,
    device: str = "auto",
    splits: list[str] | None = None,
    name: str | None = None,
    report: bool = True,
    batch_size: int | None = None,
) -> dict:
    """Score one predictor and the baselines on every evaluation split (protocol 2), or on
    `splits`; write ws.report(<name>) unless `report` is False, and return results.json.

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
    scored = choose(ws, recipe, model=model, predictor=predictor, predictions=predictions,
                    device=device, name=name)  # fmt: skip
    if splits is not None:
        inputs.splits = chosen_splits(inputs.splits, splits)
    if scored.store is not None:  # a store is scored on the evaluation splits it holds
        inputs.splits = scored.store.scored_splits(inputs.splits)
    results = new_results(recipe, samples, scored, inputs)
    results["batch_size"] = batch_size
    figures: dict[str, list[dict]] = {}
    table = None
    with progress_bar(progress, transient=True) as bar:
        for split, path in inputs.splits.items():
            reader = SplitReader(path)
            score = evaluate_split(split, reader, scored, inputs, samples, recipe, bar, batch_size)
            record_split(results, split, reader, score)
            figures[split] = score.examples
            table = reader.embedding_table
    if report:
        unconditional = unconditional_maps(scored, cfg, recipe.seed)
        folder = ws.report(report_name(scored.name))
        write_report(folder, recipe, results, inputs, figures, table, unconditional)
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
