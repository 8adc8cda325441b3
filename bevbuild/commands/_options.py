"""The options several commands share, as `Annotated` types: a command names them as
`workspace: WorkspaceOpt = None`. An option that overrides a recipe field takes its help from
the field's description (bevbuild/recipe_docs.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..recipe_docs import help_for

# Per-command overrides of the global options, so both `bevbuild -w W accumulate` and
# `bevbuild accumulate -w W` work.
WorkspaceOpt = Annotated[
    Path | None, typer.Option("--workspace", "-w", help="Workspace (overrides the global one).")
]
PipelineOpt = Annotated[
    str | None, typer.Option("--pipeline", "-p", help="Recipe (overrides the global one).")
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]

# The executor of the stages whose unit of work is a sequence (docs/cluster.md); [world] and
# [accumulate] describe these fields alike.
WorkersOpt = Annotated[
    int | None, typer.Option("--workers", min=1, help=help_for("accumulate", "workers"))
]
ExecutorOpt = Annotated[
    str | None, typer.Option("--executor", help=help_for("accumulate", "executor"))
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option(
        "--ray-address", help=help_for("accumulate", "ray_address", "Implies --executor ray")
    ),
]


def executor_choice(executor: str | None, ray_address: str | None) -> str | None:
    """The executor the options ask for: --ray-address without --executor means ray."""
    return "ray" if ray_address is not None and executor is None else executor
