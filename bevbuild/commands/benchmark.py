"""`bevbuild benchmark`: best-of-N scoring of the model and the baselines."""

from __future__ import annotations

from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, console, resolve

ORDER = 50


def register(app: typer.Typer) -> None:
    @app.command("benchmark", rich_help_panel="Stages")
    def benchmark_cmd(
        ctx: typer.Context,
        samples: Annotated[
            int | None,
            typer.Option("--samples", "-n", min=1, help="N draws per map (default: the recipe's)."),
        ] = None,
        model: Annotated[
            str | None,
            typer.Option(
                "--model", help="Model folder under WORKSPACE/models/ (default: recipe's)."
            ),
        ] = None,
        device: Annotated[
            str,
            typer.Option("--device", help="auto | cpu | cuda | cuda:N", rich_help_panel="Advanced"),
        ] = "auto",
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Score the model on every evaluation split, best of n = 1, 2, 4, …, N samples.

        Per query and mask (All: cells observed in x*; Unobs.: observed in x* but not in x)
        the best-of-n IoU, mIoU and mean cosine similarity of the model and of the
        baselines `present` (x itself) and `nearest` (each unobserved cell copies its
        nearest observed one), as the paper's Tables 1–3; definitions in docs/metrics.md.
        Writes WORKSPACE/reports/<model>/: results.json, table.md, best-of-n curves,
        conditional samples (Figure 5) and unconditional samples (Figure 6).

        [bold]Examples[/bold]

          bevbuild benchmark --samples 32
          bevbuild benchmark --samples 8 --model hvae-small
          bevbuild -w /data/ws -p paper benchmark --device cuda
        """
        from ..benchmark import benchmark, rich_tables

        ws, recipe = resolve(ctx, workspace, pipeline)
        results = benchmark(ws, recipe, samples=samples, model=model, device=device)
        out = console()
        for table in rich_tables(results):
            out.print(table)
        typer.echo(f"wrote {ws.report(results['model'])}/")
