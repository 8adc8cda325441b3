"""One evaluation split scored: the predictor under test beside the baselines, each draw
sequence seeded by the recipe's seed, then the predictor's sampling time; and the prior's
maps for the report's Figure 6."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import predictors as P
from .latency import split_latency
from .scored import Scored, scored_method
from .scoring import predictor_method, score_split
from .split import SplitReader, scored_indices, selection


@dataclass
class SplitScore:
    """What a split contributes to results.json and the figures."""

    indices: list[int]  # the scored samples
    downsample: int  # of the predictor under test
    summary: dict  # {method: summary}
    examples: list[dict]  # dense maps of the first samples, for figures
    absent: dict  # {mask: queries with no ground-truth member}
    selection: str = "evenly spaced"  # how the samples were picked (split.selection)


def warn_fallback(split: str, sequences: list[str]) -> None:
    from ..progress import warn

    warn(
        f"split {split!r}: odometry fell back to ground-truth poses for {', '.join(sequences)}"
        " (dataset attribute odometry_fallback); its x and x* are not built from estimated poses"
    )


def evaluate_split(
    split: str,
    reader: SplitReader,
    scored: Scored,
    inputs,
    samples: int,
    recipe,
    bar,
    batch_size: int = 1,
) -> SplitScore:
    """Score `scored` and the baselines on the samples of `reader` the benchmark scores
    (`split.scored_indices`), the predictor given `batch_size` maps a call; time the
    predictor's sampling when it is an object."""
    cfg, seed = recipe.benchmark, recipe.seed
    indices = scored_indices(split, reader, recipe)
    method = scored_method(scored, split, reader, samples, indices)
    methods = [method] + [
        predictor_method(b, P.baseline(b, seed, reader.embedding_table))
        for b in P.BASELINES
        if b != scored.name
    ]
    if reader.odometry_fallback:
        warn_fallback(split, reader.odometry_fallback)
    torch.manual_seed(seed)
    summary, examples, absent = score_split(
        reader,
        methods,
        inputs.queries,
        samples,
        indices,
        device=scored.device,
        keep=cfg.figures,
        progress_bar=bar,
        description=f"benchmark {split}",
        batch_size=batch_size,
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


def unconditional_maps(scored: Scored, cfg, seed: int) -> torch.Tensor | None:
    """8 maps from the predictor's prior at temperature 0.8 (its optional `unconditional`),
    when the report has figures; else None."""
    if not cfg.figures or scored.predictor is None:
        return None
    torch.manual_seed(seed)
    return P.unconditional_of(scored.predictor, scored.name, 8, 0.8)
