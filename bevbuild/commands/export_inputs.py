"""`bevbuild export-inputs --split S OUT.zarr`: the x maps a split is scored on, for models
outside Python (docs/benchmarking-your-model.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import PipelineOpt, QuietOpt, WorkspaceOpt, resolve

ORDER = 55


def register(app: typer.Typer) -> None:
    @app.command("export-inputs", rich_help_panel="Stages")
    def export_inputs_cmd(
        ctx: typer.Context,
        out: Annotated[Path, typer.Argument(help="The bevbuild-inputs/1 zarr store to write.")],
        split: Annotated[str, typer.Option("--split", help="The evaluation split.")],
        force: Annotated[
            bool,
            typer.Option(
                "--force", help="Replace OUT if it is an inputs store (anything else: refused)."
            ),
        ] = False,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Write the x maps of the samples `benchmark` scores in SPLIT, with their sample ids
        and the dataset's fingerprint (format bevbuild-inputs/1, docs/formats.md).

        Draw from them with any tool, write a bevbuild-pred/1 store and score it with
        `bevbuild benchmark --predictions PRED.zarr`; `bevbuild validate PRED.zarr` checks
        it first. It only reads the workspace (no lock, unless OUT is inside it); OUT is
        written to a temporary sibling and renamed when complete, and an existing OUT is kept
        unless --force, which replaces only a bevbuild-inputs/1 store.

        [bold]Examples[/bold]

          bevbuild export-inputs --split urban urban-inputs.zarr
        """
        from ..benchmark.stores import export_inputs
        from ..lock import hold

        ws, recipe = resolve(ctx, workspace, pipeline)
        if out.absolute().resolve().is_relative_to(ws.root.absolute().resolve()):
            hold(ctx, ws)  # OUT inside the workspace: it writes there, so one writer at a time
        path = export_inputs(ws, recipe, split, out, force=force, progress=not quiet)
        typer.echo(f"wrote {path}")
