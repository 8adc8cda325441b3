"""The `bevbuild fit-thresholds` stage: τ_q for every query, fit on the observed cells of x*
in one split (docs/metrics.md), written to WORKSPACE/thresholds.json with a histogram PNG per
query under WORKSPACE/figures/thresholds/."""

from __future__ import annotations

import numpy as np

from ..errors import BevbuildError
from ..recipe import STAGE_SECTIONS
from .fit import fit_queries
from .histograms import write_histograms
from .inputs import read_inputs
from .result import thresholds_result
from .statistics import collect_statistics

HASHED_SECTIONS = STAGE_SECTIONS["thresholds"]  # thresholds.json's `recipe_hash`


def fit_thresholds(
    ws,
    recipe,
    *,
    split: str | None = None,
    queries: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Fit τ_q for every query on the observed cells of x* in `split`; write ws.thresholds,
    a histogram PNG per query under ws.figures/thresholds/, and return thresholds.json."""
    from ..atomic import write_json
    from ..progress import bar as progress_bar

    cfg = recipe.thresholds
    split = split or cfg.split
    inputs = read_inputs(ws, recipe, split, list(queries or cfg.queries))
    rng = np.random.default_rng(recipe.seed)
    with progress_bar(progress, transient=True) as bar:
        stats = collect_statistics(inputs, cfg.member_fraction, cfg.max_per_class, rng, bar, split)
    fitted, skipped = fit_queries(
        inputs.queries, stats.pos, stats.neg,
        max_per_class=cfg.max_per_class, seed=recipe.seed, split=split,
    )  # fmt: skip
    if not fitted:
        raise BevbuildError(
            "no query could be fit: " + "; ".join(f"{q}: {r}" for q, r in skipped.items()),
            inputs.path,
        )
    recipe_hash = recipe.section_hash(*HASHED_SECTIONS)
    result = thresholds_result(inputs, cfg, split, recipe.seed, stats, fitted, skipped, recipe_hash)
    write_histograms(ws.figures / "thresholds", inputs.queries, stats.hist, fitted)
    write_json(ws.thresholds, result)
    return result
