"""What every command reads first: the global options, the workspace and the parsed recipe of
this invocation, and the console results are printed to."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace


@dataclass
class Globals:
    workspace: Path
    pipeline: str


def resolve(
    ctx: typer.Context, workspace: Path | None = None, pipeline: str | None = None
) -> tuple[Workspace, Recipe]:
    """The workspace and the parsed recipe of this invocation."""
    from ..recipe import load_recipe
    from ..workspace import Workspace

    g: Globals | None = ctx.find_object(Globals)
    ws = workspace or (g.workspace if g else Path("workspace"))
    recipe = load_recipe(pipeline or (g.pipeline if g else "quickstart"))
    return Workspace(ws), recipe


def console():
    """The console commands print results to (bevbuild.progress.console: whole tables in logs)."""
    from ..progress import console as results_console

    return results_console()
