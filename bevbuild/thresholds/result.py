"""thresholds.json as fit-thresholds writes it (read back by `bevbuild.thresholds_file`)."""

from __future__ import annotations

from ..workspace import portable


def thresholds_result(
    inputs, cfg, split: str, seed: int, stats, fitted: dict, skipped: dict, recipe_hash: str
) -> dict:
    """The fits, what they were fit on (dataset, taxonomy, seed, sampling) and the observed
    member / non-member cells per query."""
    return {
        "queries": fitted,
        "embedding_model": inputs.taxonomy.embedding_model,
        "dataset": {
            "split": split,
            "path": portable(inputs.path),  # (no absolute path: hashes equal everywhere)
            "samples": len(inputs.store),
            "recipe_hash": inputs.store.attrs.get("recipe_hash"),
        },
        "member_fraction": cfg.member_fraction,
        "taxonomy": inputs.taxonomy.name,
        "seed": seed,
        "max_per_class": cfg.max_per_class,
        "observed_cells": {
            q: {"members": int(t[1]), "non_members": int(t[0])}
            for q, t in zip(inputs.queries, stats.totals, strict=True)
        },
        "skipped": skipped,
        "recipe_hash": recipe_hash,
    }
