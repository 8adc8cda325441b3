"""`bevbuild run`: the whole pipeline, resuming where it stopped."""

from __future__ import annotations

from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, console, resolve
from ._context import check_terms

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
        # and a mistyped query, before the stages before its own run for minutes
        for section in ("thresholds", "benchmark"):
            where = f"{recipe.source}: [{section}] queries"
            check_terms(getattr(recipe, section).queries, recipe, where, typos_only=True)
        fresh = not ws.root.is_dir() or not any(ws.root.iterdir())
        hold(ctx, ws, *output_folders(ws, recipe))  # one writer; writable (bevbuild/lock.py)
        out = console()
        out.print(f"pipeline {recipe.name!r} ({recipe.source}) in {ws.root}", markup=False)
        if fresh and pipeline is None and _default(ctx, "pipeline"):
            out.print(first_run_note(recipe), markup=False)
        summaries = stage_summaries()

        def done(result) -> None:  # each stage's summary as its own command prints it
            if result.stage in summaries:
                summaries[result.stage](ws, recipe, result.output, out)

        results = run(ws, recipe, force=force, start=start, until=until, log=out.print, done=done)
        total = sum(r.seconds for r in results)
        ran = [r.stage for r in results if r.status == "ran"]
        out.print(f"stages run: {', '.join(ran) or 'none'} ({total:.0f} s)")
        report = report_folder(ws, recipe) / "results.json"  # the predictor it scored
        if report.is_file() and (until is None or stage_name(until) == "benchmark"):
            if "benchmark" not in ran:  # up to date: its table from the report
                from ..benchmark import rich_tables

                for table in rich_tables(json.loads(report.read_text())):
                    out.print(table)
            out.print(f"report: {report.parent}/", markup=False)


# What `make demo` (the quickstart from an empty workspace) takes on 2 CPU cores, most of it
# training: the first-run note quotes it (README.md, "Quickstart result").
QUICKSTART_MINUTES = 17


def first_run_note(recipe) -> str:
    """What `bevbuild run` says before it starts the default recipe in an empty workspace."""
    about = (
        f"; from an empty workspace it takes about {QUICKSTART_MINUTES} minutes on 2 CPU cores,"
        " most of it training (`bevbuild -p tiny run` is a one-minute smoke run)"
        if recipe.name == "quickstart"
        else ""
    )
    return (
        f"no --pipeline given: running the shipped recipe {recipe.name!r}"
        f" ({recipe.description.rstrip('.')}){about}. Other recipes: `-p NAME|FILE`"
        " (pipelines/, docs/recipes.md)."
    )


def _default(ctx: typer.Context, name: str) -> bool:
    """Whether the global option `name` was left at its default (not given before the
    command either)."""
    source = ctx.find_root().get_parameter_source(name)
    return source is None or source.name in ("DEFAULT", "DEFAULT_MAP")


def stage_summaries() -> dict:
    """Each stage's summary printer, the one its own command prints with (world and
    accumulate print their tables inside the stage)."""
    from . import accumulate, benchmark, fit_thresholds, train

    return {
        "accumulate": accumulate.summary,
        "thresholds": fit_thresholds.summary,
        "train": train.summary,
        "benchmark": benchmark.summary,
    }
