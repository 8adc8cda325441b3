"""`bevbuild show DATASET --index I`: one sample as a PNG (x and x*, as the paper shows them)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, free_text_note, resolve

ORDER = 75


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Inspect")
    def show(
        ctx: typer.Context,
        dataset: Annotated[Path, typer.Argument(help="A dataset, e.g. workspace/bev/train.zarr.")],
        index: Annotated[int, typer.Option("--index", "-i", help="Sample index.")] = 0,
        query: Annotated[
            str | None,
            typer.Option(
                "--query", "-q", help="Also show sufficient similarity to this taxonomy term."
            ),
        ] = None,
        free_text: Annotated[
            bool,
            typer.Option("--text", help="--query is free text, even where it is near a term."),
        ] = False,
        out: Annotated[
            Path | None,
            typer.Option(
                "--out", "-o", help="PNG path (default WORKSPACE/figures/<split>-<i>.png)."
            ),
        ] = None,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Draw one sample of a dataset as a PNG: x and x*, as the paper's figures show them.

        PCA-RGB images of the cell embeddings, the cells in class colours, and with
        [bold]--query[/bold] the cells sufficiently similar to it (τ from
        WORKSPACE/thresholds.json). A query that is not a taxonomy term is free text,
        embedded with the taxonomy's model; one near a term (`roadd`) is refused with the
        term unless [bold]--text[/bold].

        [bold]Examples[/bold]

          bevbuild show workspace/bev/train.zarr --index 0
          bevbuild show workspace/bev/urban.zarr -i 12 --query road
          bevbuild show workspace/bev/urban.zarr -i 3 -q "zebra crossing" -o crossing.png
          bevbuild show workspace/bev/urban.zarr -i 3 -q "roads" --text
        """
        from ..dataset import open_dataset
        from ..errors import BevbuildError
        from ..lock import check_writable
        from ..sample_figure import query_taxonomy, render

        ws, _ = resolve(ctx, workspace, pipeline)
        store = open_dataset(dataset)
        if not -len(store) <= index < len(store):
            raise BevbuildError(
                f"index {index} out of range (the dataset has {len(store)} samples)", dataset
            )
        index %= len(store)
        if query:
            note = free_text_note(query_taxonomy(store), query, free_text)
            if note is not None:
                typer.echo(f"note: {note}", err=True)
        target = out or ws.figures / f"{dataset.stem}-{index}.png"
        if target.is_dir():
            raise BevbuildError("is a folder; give the PNG's path (--out FILE.png)", target)
        check_writable(target.parent)  # before the drawing: one line, not a traceback
        written = render(store, index, target, query, ws)
        typer.echo(f"{written}")
