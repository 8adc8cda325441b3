"""`bevbuild validate PATH`: check a sensor log (or a BEV dataset)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import resolve

ORDER = 80


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Inspect")
    def validate(
        ctx: typer.Context,
        path: Annotated[Path, typer.Argument(help="A sequence folder (logs/<seq>) or a dataset.")],
    ) -> None:
        """Check a sensor-log directory or a BEV dataset; one line per problem, exit 2 if invalid.

        A dataset is read whole, every chunk of every sample (with a progress bar): a damaged
        chunk, a missing array or one whose metadata does not parse is a line of its own.

        [bold]Examples[/bold]

          bevbuild validate workspace/logs/town-000
          bevbuild validate workspace/bev/train.zarr
          bevbuild validate predictions.zarr   (a bevbuild-pred/1 store, against -w's datasets)
          bevbuild validate urban-inputs.zarr  (what export-inputs wrote)
        """
        from ..errors import BevbuildError
        from ..validation import validate_path

        if not path.exists():
            raise BevbuildError("no such file or directory", path)
        from ..benchmark.predictors import validate_predictions
        from ..benchmark.stores import is_inputs, is_predictions, validate_inputs

        if is_predictions(path):  # checked against the workspace's datasets (-w, -p)
            kind, problems = (
                "bevbuild-pred/1 predictions",
                validate_predictions(path, *resolve(ctx)),
            )
        elif is_inputs(path):
            kind, problems = "bevbuild-inputs/1 inputs", validate_inputs(path)
        else:
            kind, problems = validate_path(path, progress=True)
        if problems:
            for line in problems:
                typer.echo(line, err=True)
            typer.echo(f"{path}: invalid {kind} ({len(problems)} problem(s))", err=True)
            raise typer.Exit(2)
        typer.echo(f"{path}: valid {kind}")
