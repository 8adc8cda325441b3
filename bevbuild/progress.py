"""Progress bars for long work and the console results are printed to (rich): the one
facade every stage uses.

`bar(enabled)` is a rich `Progress` when enabled and otherwise a quiet stand-in with the
same methods (`add_task`, `advance`, `update`, `start`, `stop`, a context manager), so
callers never branch on whether progress is shown.
"""

from __future__ import annotations

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress(transient: bool = False) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=transient,
    )


class Quiet:
    """A progress bar that shows nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add_task(self, *args, **kwargs) -> int:
        return 0

    def advance(self, *args, **kwargs) -> None:
        pass

    def update(self, *args, **kwargs) -> None:
        pass

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


def bar(enabled: bool = True, transient: bool = False) -> Progress | Quiet:
    """A progress bar when `enabled`, else one that shows nothing."""
    return progress(transient=transient) if enabled else Quiet()


LOG_WIDTH = 240  # columns of the console when output is not a terminal (a log, a pipe)


def console(stderr: bool = False):
    """The console results are printed to: a terminal's own width, or, when the output is a
    file or a pipe, LOG_WIDTH columns, so that a wide table reaches a log whole instead of
    being cut at 80 columns (tables take only the width they need)."""
    import sys

    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    wide = None if stream.isatty() else LOG_WIDTH
    return Console(stderr=stderr, highlight=False, width=wide)


def warn(message: str, colour: str = "yellow") -> None:
    """A warning on stderr, whatever the progress setting, on one line in a log too."""
    console(stderr=True).print(f"[bold {colour}]warning:[/] {message}")
