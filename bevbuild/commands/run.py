"""`bevbuild run`: the whole pipeline, resuming where it stopped."""

from __future__ import annotations

from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, console, resolve

ORDER = 60


def register(app: typer.Typer) -> None:
    @app.command("run", rich_help_panel="Pipeline")
    def run_cmd(
        ctx: typer.Context,
        force: Annotated[
            bool, typer.Option("--force", help="Rerun every stage, even those up to date.")
        ] = False,
        start: Annotated[
            str | None,
            typer.Option(
                "--from",
                help="Start at this stage (a command's name, as --until); the earlier ones'"
                " outputs must be in the workspace.",
            ),
        ] = None,
        until: Annotated[
            str | None,
            typer.Option(
                "--until",
                help="Stop after this stage: generate-world, accumulate, fit-thresholds, train or"
                " benchmark.",
            ),
        ] = None,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Run every stage in order: generate-world, accumulate, fit-thresholds, train,
        benchmark; then print the benchmark table.

        A stage whose recipe sections and inputs (by content) are unchanged since its last
        complete run is skipped (stamps in WORKSPACE/.stamps/), so a rerun after an
        interruption resumes, and an interrupted training continues from its last
        checkpoint. Datasets are rebuilt per split: adding an evaluation split builds that
        split and reruns the benchmark only (docs/reliability.md).

        [bold]Examples[/bold]

          bevbuild run
          bevbuild --workspace /data/ws --pipeline paper run
          bevbuild run --until fit-thresholds
          bevbuild run --from train
          bevbuild run --force
        """
        import json

        from ..lock import hold
        from ..runner import output_folders, report_folder, run, stage_name

        ws, recipe = resolve(ctx, workspace, pipeline)
        for name in (start, until):  # a mistyped stage is refused before the lock is taken
            if name is not None:
                stage_name(name)
        hold(ctx, ws, *output_folders(ws, recipe))  # one writer; writable (bevbuild/lock.py)
        out = console()
        out.print(f"pipeline {recipe.name!r} ({recipe.source}) in {ws.root}")
        results = run(ws, recipe, force=force, start=start, until=until, log=out.print)
        total = sum(r.seconds for r in results)
        ran = [r.stage for r in results if r.status == "ran"]
        out.print(f"stages run: {', '.join(ran) or 'none'} ({total:.0f} s)")
        report = report_folder(ws, recipe) / "results.json"  # the predictor it scored
        if report.is_file() and (until is None or stage_name(until) == "benchmark"):
            from ..benchmark import rich_tables

            for table in rich_tables(json.loads(report.read_text())):
                out.print(table)
            out.print(f"report: {report.parent}/")
