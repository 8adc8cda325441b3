"""`bevbuild accumulate`: sensor logs -> BEV datasets (x past->present, x* past->future)."""

from __future__ import annotations

from typing import Annotated

import typer

from ..recipe_docs import help_for
from . import PipelineOpt, WorkspaceOpt, console, resolve
from ._options import ExecutorOpt, QuietOpt, RayAddressOpt, WorkersOpt, executor_choice

ORDER = 20


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Stages")
    def accumulate(
        ctx: typer.Context,
        poses: Annotated[
            str | None, typer.Option("--poses", help=help_for("accumulate", "poses"))
        ] = None,
        splits: Annotated[
            str | None,
            typer.Option("--splits", help="Comma-separated splits to build (default: all)."),
        ] = None,
        workers: WorkersOpt = None,
        executor: ExecutorOpt = None,
        ray_address: RayAddressOpt = None,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Accumulate the logs of every split into BEV datasets WORKSPACE/bev/<split>.zarr.

        Per sequence: odometry (its error against ground truth: WORKSPACE/bev/odometry.json),
        a present frame every spacing_m of travel with past_horizon_m before and
        future_horizon_m after it, x (past to present) and x* (past to future) binned in the
        ego frame of the present, heading up. The [bold]train[/bold] split is augmented.
        A run that is cut off keeps what it finished (WORKSPACE/bev/.partial/) until its
        splits are complete: run it again and it does only the rest.

        [bold]Examples[/bold]

          bevbuild accumulate
          bevbuild accumulate --poses gt
          bevbuild accumulate --splits urban,highway
          bevbuild -p paper accumulate --poses open3d
          bevbuild accumulate --executor ray --ray-address 10.0.0.1:6379
        """
        from ..accumulate import accumulate as run
        from ..lock import hold

        ws, recipe = resolve(ctx, workspace, pipeline)
        hold(ctx, ws, ws.bev)  # one writer per workspace; bev/ writable (bevbuild/lock.py)
        names = [s.strip() for s in splits.split(",") if s.strip()] if splits else None
        result = run(
            ws,
            recipe,
            poses=poses,
            splits=names,
            workers=workers,
            executor=executor_choice(executor, ray_address),
            ray_address=ray_address,
            progress=not quiet,
        )
        if poses in (None, recipe.accumulate.poses):  # built as `bevbuild run` would build it
            from ..runner import record_keys

            record_keys(ws, recipe, list(result["splits"]))
        summary(ws, recipe, result, console())


def summary(ws, recipe, result: dict, out) -> None:
    """What `accumulate` prints after its tables (`bevbuild run` too): the samples built."""
    total = sum(s["samples"] for s in result["splits"].values())
    out.print(f"{ws.bev}: {total} samples in {len(result['splits'])} split(s)", markup=False)
