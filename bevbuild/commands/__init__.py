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
# The executor of the stages whose unit of work is a sequence (docs/cluster.md).
ExecutorOpt = Annotated[
    str | None,
    typer.Option(
        "--executor",
        help="local (a process pool of --workers) or ray (a Ray task per sequence)."
        " Default: the recipe's.",
    ),
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        help="A running Ray cluster, HOST:PORT (implies --executor ray); the workers "
        "need bevbuild and this workspace at the same path.",
    ),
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
    """The console commands print results to (bevbuild.progress.console: whole tables in logs)."""
    from ..progress import console as results_console

    return results_console()
