"""The `bevbuild` command: one Typer app; each stage's command lives in bevbuild/commands/.

Imports here are light so `bevbuild --help` is instant; commands import their stage inside.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path
from typing import Annotated

import typer

from . import __version__
from .errors import BevbuildError

HELP = """\
Build open-vocabulary bird's-eye-view world-model datasets from LiDAR logs, and train and
score a reference predictive world model on them.

[bold]Quickstart[/bold] (every stage reads the one before it from the workspace):

  [green]bevbuild generate-world[/green]          procedural world  -> workspace/logs/
  [green]bevbuild accumulate[/green]              BEV pairs         -> workspace/bev/*.zarr
  [green]bevbuild fit-thresholds[/green]          thresholds        -> workspace/thresholds.json
  [green]bevbuild train[/green]                   reference HVAE    -> workspace/models/hvae/
  [green]bevbuild benchmark --samples 32[/green]  best-of-N IoU     -> workspace/reports/hvae/

  [green]bevbuild run[/green]                     all of the above, resuming where it stopped

[bold]Other examples[/bold]

  bevbuild --workspace /data/ws --pipeline paper run
  bevbuild validate workspace/logs/town-000
  bevbuild taxonomy show carla
  bevbuild taxonomy query "zebra crossing"
"""

app = typer.Typer(
    name="bevbuild",
    help=HELP,
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"bevbuild {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    workspace: Annotated[
        Path, typer.Option("--workspace", "-w", help="Workspace directory of all stages.")
    ] = Path("workspace"),
    pipeline: Annotated[
        str,
        typer.Option("--pipeline", "-p", help="Recipe: a TOML file or a name in pipelines/."),
    ] = "quickstart",
    version: Annotated[
        bool | None,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = None,
) -> None:
    from .commands import Globals

    ctx.obj = Globals(workspace=workspace, pipeline=pipeline)


def _register_commands() -> None:
    from . import commands

    modules = []
    for info in pkgutil.iter_modules(commands.__path__):
        if info.name.startswith("_"):
            continue
        modules.append(importlib.import_module(f"{commands.__name__}.{info.name}"))
    for module in sorted(modules, key=lambda m: (getattr(m, "ORDER", 100), m.__name__)):
        module.register(app)


_register_commands()


def main(argv: list[str] | None = None) -> int:
    """Entry point: BevbuildError becomes `error: ...` on stderr and exit code 2.

    Usage errors (missing argument, bad choice) are click's own: a usage message and exit 2.
    """
    try:
        app(args=argv, prog_name="bevbuild")
    except SystemExit as exc:  # standalone mode always ends here, success included
        if exc.code is None:
            return 0
        code = exc.code if isinstance(exc.code, int) else 1
        if code == INTERRUPTED:  # typer turns Ctrl-C into Exit(130) before we see it
            print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return code
    except BevbuildError as exc:
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return INTERRUPTED
    return 0


INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C
INTERRUPTED_MESSAGE = "interrupted; rerun to resume"


def one_line(message: str) -> str:
    """An error message as the one line the CLI promises: a multi-line reason (a torch
    state-dict report, say) is cut to its first line with the count of what was left out."""
    lines = [line.strip() for line in message.strip().splitlines() if line.strip()]
    text = lines[0] if lines else message
    if len(lines) > 1:
        text += f" (… {len(lines) - 1} more lines)"
    return text


if __name__ == "__main__":
    sys.exit(main())
