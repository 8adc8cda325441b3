"""CLI commands. Each module here defines `register(app)` and an `ORDER` for the help listing;
`bevbuild.cli` discovers them. Keep imports at module level light (typer, stdlib): import the
stage's heavy modules inside the command function.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace


@dataclass
class Globals:
    workspace: Path
    pipeline: str


# Per-command overrides of the global options, so both `bevbuild -w W accumulate` and
# `bevbuild accumulate -w W` work.
WorkspaceOpt = Annotated[
    Path | None, typer.Option("--workspace", "-w", help="Workspace (overrides the global one).")
]
PipelineOpt = Annotated[
    str | None, typer.Option("--pipeline", "-p", help="Recipe (overrides the global one).")
]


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
    from rich.console import Console

    return Console(stderr=False, highlight=False)
