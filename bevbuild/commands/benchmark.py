"""`bevbuild benchmark`: best-of-N scoring of a predictor and the baselines (protocol 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..recipe_docs import help_for
from . import PipelineOpt, QuietOpt, WorkspaceOpt, console, resolve

ORDER = 50


def register(app: typer.Typer) -> None:
    @app.command("benchmark", rich_help_panel="Stages")
    def benchmark_cmd(
        ctx: typer.Context,
        samples: Annotated[
            int | None,
            typer.Option("--samples", "-n", min=1, help=help_for("benchmark", "samples")),
        ] = None,
        model: Annotated[
            str | None,
            typer.Option("--model", help=help_for("model", "name")),
        ] = None,
        predictor: Annotated[
            str | None,
            typer.Option("--predictor", help=help_for("benchmark", "predictor")),
        ] = None,
        predictions: Annotated[
            Path | None,
            typer.Option(
                "--predictions",
                help="Score a bevbuild-pred/1 store of draws (docs/formats.md) instead.",
            ),
        ] = None,
        device: Annotated[
            str,
            typer.Option("--device", help="auto | cpu | cuda | cuda:N", rich_help_panel="Advanced"),
        ] = "auto",
        batch_size: Annotated[
            int | None,
            typer.Option(
                "--batch-size",
                min=1,
                help=help_for("benchmark", "batch_size"),
                rich_help_panel="Advanced",
            ),
        ] = None,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Score a predictor on every evaluation split, best of n = 1, 2, 4, …, N samples
        (protocol bevbuild-benchmark/3).

        Per query and mask (All: cells observed in x*; Unobs.: observed in x* but not in x)
        the pooled best-of-n IoU (one draw per sample, chosen jointly over the queries), mIoU
        and mean cosine similarity of the predictor and of the baselines `present` (x
        itself) and `nearest` (each unobserved cell copies its nearest observed one), as the
        paper's Tables 1–3; definitions in docs/metrics.md. The predictor is the trained
        model, any object with sample(x, n) (--predictor; docs/benchmarking-your-model.md)
        or a store of draws (--predictions). Writes WORKSPACE/reports/<name>/: results.json,
        table.md, best-of-n curves, conditional samples (Figure 5) and unconditional samples
        (Figure 6).

        [bold]Examples[/bold]

          bevbuild benchmark --samples 32
          bevbuild benchmark --samples 8 --model hvae-small
          bevbuild benchmark --predictor mypkg.world_model:Predictor --batch-size 8
          bevbuild benchmark --predictions preds.zarr --samples 8
          bevbuild -w /data/ws -p paper benchmark --device cuda
        """
        from ..benchmark import benchmark
        from ..lock import hold

        ws, recipe = resolve(ctx, workspace, pipeline)
        hold(ctx, ws, ws.root / "reports")  # before the scoring (bevbuild/lock.py)
        results = benchmark(
            ws,
            recipe,
            samples=samples,
            model=model,
            predictor=predictor,
            predictions=predictions,
            device=device,
            batch_size=batch_size,
            progress=not quiet,
        )
        summary(ws, recipe, results, console())


def summary(ws, recipe, results: dict, out) -> None:
    """What `benchmark` prints (`bevbuild run` too): the tables, then where the report is."""
    from ..benchmark import rich_tables
    from ..benchmark.predictors import report_name

    for table in rich_tables(results):
        out.print(table)
    out.print(f"wrote {ws.report(report_name(results['model']))}/", markup=False)
