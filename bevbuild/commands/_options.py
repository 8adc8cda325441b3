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


def with_workspace_options(callback):
    """`callback` with --workspace/-w and --pipeline/-p of its own where it has none, so
    every command takes them after its name too (`bevbuild validate PATH -w WS`): given
    there, they replace the global ones for this invocation (what `resolve` reads)."""
    import functools
    import inspect

    signature = inspect.signature(callback, eval_str=True)
    options = {"workspace": WorkspaceOpt, "pipeline": PipelineOpt}
    missing = [name for name in options if name not in signature.parameters]
    if not missing:
        return callback
    takes_ctx = next(
        (p.name for p in signature.parameters.values() if p.annotation is typer.Context), None
    )

    @functools.wraps(callback)
    def wrapper(*args, **kwargs):
        from ._context import Globals

        ctx = kwargs[takes_ctx] if takes_ctx else kwargs.pop("_ctx")
        given = {name: kwargs.pop(name) for name in missing}
        g = ctx.find_object(Globals)
        for name, value in given.items():
            if g is not None and value is not None:
                setattr(g, name, value)
        return callback(*args, **kwargs)

    extra = [
        inspect.Parameter(
            name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=options[name]
        )  # fmt: skip
        for name in missing
    ]
    if not takes_ctx:
        extra.append(
            inspect.Parameter("_ctx", inspect.Parameter.KEYWORD_ONLY, annotation=typer.Context)
        )
    params = [*signature.parameters.values(), *extra]  # keyword-only ones last, as required
    wrapper.__signature__ = signature.replace(parameters=params)
    wrapper.__annotations__ = {p.name: p.annotation for p in params}
    return wrapper
