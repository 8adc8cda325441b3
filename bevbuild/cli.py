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
from pydantic import ValidationError
from typer.core import TyperGroup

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


def _untyped_flags(params) -> None:
    """A flag takes no value, so its help shows no type (typer would print `<bool>`)."""
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""


class BevbuildGroup(TyperGroup):
    """The app's command group: flags shown without a type, for its commands and theirs."""

    def get_params(self, ctx):
        params = super().get_params(ctx)
        _untyped_flags(params)
        return params

    def get_command(self, ctx, cmd_name):
        command = super().get_command(ctx, cmd_name)
        pending = [command] if command is not None else []
        while pending:
            cmd = pending.pop()
            _untyped_flags([*cmd.params, cmd.get_help_option(ctx)])
            pending += list(getattr(cmd, "commands", {}).values())
        return command


app = typer.Typer(
    name="bevbuild",
    cls=BevbuildGroup,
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
    # -w/-p after any command's name, as before it (docs/architecture.md, Conventions)
    infos = [*app.registered_commands]
    for group in app.registered_groups:
        infos += group.typer_instance.registered_commands
    for info in infos:
        info.callback = commands.with_workspace_options(info.callback)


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
    except ValidationError as exc:  # a value checked by a schema outside a recipe file
        print(f"error: {validation_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return INTERRUPTED
    except OSError as exc:  # a full disk anywhere (zarr, torch, a log): one line, the path
        from .atomic import disk_full

        where = exc.filename or _workspace_of(sys.argv[1:] if argv is None else argv)
        full = disk_full(exc, Path(where)) if exc.errno is not None else None
        if full is None:
            raise
        print(f"error: {full}", file=sys.stderr)
        return 2
    return 0


def _workspace_of(argv: list[str]) -> str:
    """The workspace a command line names (-w/--workspace), for an error that names no file."""
    for i, arg in enumerate(argv):
        if arg in ("-w", "--workspace") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--workspace="):
            return arg.split("=", 1)[1]
    return "workspace"


INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C
INTERRUPTED_MESSAGE = "interrupted; rerun to resume"


def validation_line(exc: ValidationError) -> str:
    """A pydantic error as one line of ours: the key and the reason, no pydantic prefixes."""
    from .errors import pydantic_message

    errors = exc.errors()
    first = errors[0]
    key = ".".join(str(p) for p in first["loc"])
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return (f"{key}: " if key else "") + pydantic_message(first["msg"]) + more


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
