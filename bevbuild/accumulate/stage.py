"""The accumulate stage, as a table of contents: check what a run reads, run phase 1
(odometry) and phase 2 (the samples, split stores and accumulation) on one queue, assemble
and publish the splits, report."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace


def accumulate(
    ws: Workspace,
    recipe: Recipe,
    *,
    poses: str | None = None,
    splits: list[str] | None = None,
    workers: int | None = None,
    executor: str | None = None,
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Build `ws.dataset(split)` for every split (or those named) and write `ws.odometry`.

    Odometry is one unit of work per sequence, accumulation one per run of a sequence's
    samples, each started once its sequence's odometry is in (`work.run_stage`),
    run by `executor` (default the recipe's: local, `workers` processes; or ray); the two
    phases' seconds overlap. What a cut-off run finished is kept under
    `WORKSPACE/bev/.partial/` (resume.Partial) until its splits are complete, and a rerun
    does only the rest.

    Returns {"splits": {split: {"path", "samples", "sequences", "bytes"}}, "sequences":
    {sequence: {"samples", "saturated_cells", "peak_map_entries", "peak_cached_frames",
    "seconds"}}, "odometry": {sequence: entry}, "excluded": [sequences], "resumed":
    {"odometry", "accumulate": [sequences an earlier run had finished]}, "phase_seconds":
    {"odometry", "accumulate"}, "seconds"}.
    """
    from ..executor import resolve_settings, session
    from .inputs import check_fits, context
    from .odometry import write_odometry_report
    from .report import Bars, print_tables, warn_fallback
    from .resume import Partial
    from .samples import finish_splits
    from .work import TaskPool, run_stage

    t_start = time.perf_counter()
    ctx = context(ws, recipe, poses, splits)
    cfg, tax = recipe.accumulate, ctx.tax
    bars = Bars(progress)
    pool = TaskPool(*resolve_settings(cfg, workers, executor, ray_address))
    check_fits(  # before any work: a grid that cannot fit leaves no bev/.partial behind
        cfg.grid_size,
        len(tax) if ctx.mode == "counts" else tax.dim,
        1 + (cfg.augment.copies if "train" in ctx.splits else 0),
        ctx.mode,
        1 if pool.executor == "ray" else pool.workers,
        recipe.source,
    )
    partial = Partial(ws.bev)
    with session(pool.executor, pool.workers, pool.ray_address), bars.showing():
        run = run_stage(ctx, partial, pool, bars)
    odometry = run.odometry
    summaries, per_sequence = finish_splits(ctx, partial, run.staged, odometry, run.dynamic)
    write_odometry_report(ws.odometry, odometry.entries)
    recipe.write_resolved(ws.bev)
    partial.finish(ctx.logs.names)
    result = {
        "splits": summaries,
        "sequences": per_sequence,
        "odometry": odometry.entries,
        "excluded": odometry.excluded,
        "resumed": {"odometry": odometry.resumed, "accumulate": run.resumed},
        "phase_seconds": run.seconds,
        "seconds": time.perf_counter() - t_start,
    }
    if progress:
        print_tables(result)
    warn_fallback(odometry.entries)
    return result
