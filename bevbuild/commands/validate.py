"""`bevbuild validate PATH`: check a sensor log (or a BEV dataset)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

ORDER = 80


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Inspect")
    def validate(
        path: Annotated[Path, typer.Argument(help="A sequence folder (logs/<seq>) or a dataset.")],
    ) -> None:
        """Check a sensor-log directory or a BEV dataset; one line per problem, exit 2 if invalid.

        [bold]Examples[/bold]

          bevbuild validate workspace/logs/town-000
          bevbuild validate workspace/bev/train.zarr
        """
        from ..errors import BevbuildError
        from ..validation import validate_path

        if not path.exists():
            raise BevbuildError("no such file or directory", path)
        kind, problems = validate_path(path)
        if problems:
            for line in problems:
                typer.echo(line, err=True)
            typer.echo(f"{path}: invalid {kind} ({len(problems)} problem(s))", err=True)
            raise typer.Exit(2)
        typer.echo(f"{path}: valid {kind}")
