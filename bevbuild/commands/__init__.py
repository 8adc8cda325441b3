"""CLI commands. Each module here defines `register(app)` and an `ORDER` for the help listing;
`bevbuild.cli` discovers them (modules whose name starts with `_` are helpers, not commands).
Keep imports at module level light (typer, stdlib): import the stage's heavy modules inside the
command function.

`_context.py` holds what a command reads first (the workspace and the recipe), `_options.py`
the options several commands share.
"""

from ._context import Globals, console, free_text_note, resolve
from ._options import (
    ExecutorOpt,
    PipelineOpt,
    QuietOpt,
    RayAddressOpt,
    WorkersOpt,
    WorkspaceOpt,
    executor_choice,
    with_workspace_options,
)

__all__ = [
    "ExecutorOpt",
    "Globals",
    "PipelineOpt",
    "QuietOpt",
    "RayAddressOpt",
    "WorkersOpt",
    "WorkspaceOpt",
    "console",
    "executor_choice",
    "free_text_note",
    "resolve",
    "with_workspace_options",
]
