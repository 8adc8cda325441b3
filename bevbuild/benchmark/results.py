"""results.json of `bevbuild benchmark` (docs/metrics.md): what was scored, on what (hashes of
the model, thresholds and datasets), and per split each method's summary."""

from __future__ import annotations

PROTOCOL = "bevbuild-benchmark/3"


def new_results(recipe, samples: int, scored, inputs) -> dict:
    """results.json before any split is scored."""
    from .. import __version__
    from ..metrics import best_of_n_values
    from ..model.device import runtime

    return {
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
        "device": str(scored.device),
        "runtime": runtime(),  # the CPU kernels and threads the draws were made with
        "temperature": recipe.benchmark.temperature,
        "hashes": {
            "model": (scored.description.get("identity") or {}).get("checkpoint_hash"),
            "thresholds": inputs.thresholds_hash,
            "datasets": {},
        },
        "odometry_fallback": {},
        "splits": {},
    }


def record_split(results: dict, split: str, reader, score) -> None:
    """Add a scored split (a SplitScore of `reader`'s dataset) to results.json."""
    results["downsample"] = score.downsample
    results["splits"][split] = {
        "samples": len(score.indices),
        "dataset_samples": len(reader),
        "selection": score.selection,
        "absent": score.absent,
        "odometry_fallback": reader.odometry_fallback,
        "methods": score.summary,
    }
    results["odometry_fallback"][split] = reader.odometry_fallback
    results["hashes"]["datasets"][split] = {
        "content_hash": reader.content_hash,
        "recipe_hash": reader.attrs.get("recipe_hash"),
        "samples": len(reader),
    }
