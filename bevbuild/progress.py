"""Progress bars for long work and the console results are printed to (rich): the one
facade every stage uses.

`bar(enabled)` is a rich `Progress` when enabled on a terminal, progress lines
(`LogLines`) when enabled and the output is a log or a pipe, and otherwise rich's disabled
`Progress` (`quiet()`), all with the same methods (`add_task`, `advance`, `update`, `start`,
`stop`, a context manager), so callers never branch on whether or how progress is shown.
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


def quiet() -> Progress:
    """A progress bar that shows nothing: rich's own, disabled."""
    return Progress(disable=True)


def progress(transient: bool = False) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=transient,
    )


class LogLines:
    """Progress as lines, for output that is not a terminal (a log, a pipe), where a bar
    draws nothing until it ends: a line at least every `interval` seconds while started
    (the unfinished tasks, or the last one finished while the stage works on), and a line
    when a task completes. The same methods as a rich `Progress`."""

    def __init__(self, interval: float | None = None, label: str | None = None):
        import threading

        self.interval = LOG_INTERVAL_S if interval is None else interval
        self.label = label  # a stage's heartbeat (`heartbeat`): quiet while bars print
        self._tasks: dict[int, dict] = {}
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = self._last = 0.0

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def add_task(self, description: str, total: float | None = None, completed: float = 0,
                 **kwargs) -> int:  # fmt: skip
        with self._lock:
            task = len(self._tasks)
            self._tasks[task] = {"description": description, "total": total,
                                 "completed": completed, "said_done": False}  # fmt: skip
        return task

    def advance(self, task: int, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def update(self, task: int, *, total=None, completed=None, advance=None, description=None,
               **kwargs) -> None:  # fmt: skip
        with self._lock:
            t = self._tasks[task]
            for key, value in (("total", total), ("completed", completed),
                               ("description", description)):  # fmt: skip
                if value is not None:
                    t[key] = value
            if advance is not None:
                t["completed"] += advance
            finished = t["total"] is not None and t["completed"] >= t["total"]
            say = finished and not t["said_done"]
            t["said_done"] |= finished
        if say:
            self._print([t], "done")

    def start(self) -> None:
        import threading
        import time

        if self._thread is not None:
            return
        self._t0 = self._last = time.monotonic()
        if self.label is None:
            _ACTIVE[0] += 1
        self._stopped.clear()
        self._thread = threading.Thread(target=self._beat, daemon=True, name="progress-lines")
        self._thread.start()

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stopped.set()
        self._thread.join()
        self._thread = None
        if self.label is None:
            _ACTIVE[0] -= 1

    def _beat(self) -> None:
        import time

        # after any line, wait for the rest of the interval; stop() ends the wait
        while not self._stopped.wait(max(0.0, self.interval - (time.monotonic() - self._since()))):
            if time.monotonic() - self._since() < self.interval:
                continue
            if self.label is not None:
                if _ACTIVE[0] > 0:  # a bar is up and beats itself: look again shortly
                    if self._stopped.wait(min(1.0, self.interval)):
                        return
                    continue
                self._print([], f"{self.label}: working")
                continue
            self._last = time.monotonic()
            with self._lock:
                tasks = [dict(t) for t in self._tasks.values()]
            running = [t for t in tasks if not t["said_done"]]
            if running or not tasks:
                self._print(running, "" if running else "working")
            else:  # every task done, the stage not yet: what it finished last
                self._print(tasks[-1:], "done; still working")

    def _since(self) -> float:
        """When the last line this beat counts was printed: its own, or for a heartbeat
        any progress line's."""
        return max(self._last, _LAST_LINE[0]) if self.label is not None else self._last

    def _print(self, tasks: list[dict], state: str) -> None:
        import sys
        import time

        self._last = _LAST_LINE[0] = time.monotonic()
        elapsed = self._last - self._t0
        parts = []
        for t in tasks[:MAX_TASKS_A_LINE]:
            done, total = t["completed"], t["total"]
            count = f"{done:,.0f}" + (f"/{total:,.0f}" if total else "")
            pct = f" ({100 * done / total:.0f} %)" if total else ""
            parts.append(f"{t['description']}: {count}{pct}")
        if len(tasks) > MAX_TASKS_A_LINE:
            parts.append(f"{len(tasks) - MAX_TASKS_A_LINE} more running")
        line = f"[{_clock(elapsed)}] " + "; ".join(parts) + (f" {state}" if state else "")
        line = line.replace("]  ", "] ")
        print(line, file=sys.stdout, flush=True)


LOG_INTERVAL_S = 30.0  # the longest a long stage stays silent in a log
MAX_TASKS_A_LINE = 4
_LAST_LINE = [0.0]  # when any LogLines last printed (time.monotonic)
_ACTIVE = [0]  # bars (LogLines without a label) started and not stopped


def heartbeat(label: str, enabled: bool = True) -> Progress | LogLines:
    """Around a whole stage where the output is not a terminal: `[elapsed] LABEL: working`
    whenever no progress line was printed for LOG_INTERVAL_S (between a stage's bars, or in
    work that has none), so a log never goes quiet for longer; on a terminal, nothing."""
    import sys

    return LogLines(label=label) if enabled and not sys.stdout.isatty() else quiet()


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}"


def bar(enabled: bool = True, transient: bool = False) -> Progress | LogLines:
    """A progress bar when `enabled` (lines every LOG_INTERVAL_S when the output is not a
    terminal), else one that shows nothing."""
    import sys

    if not enabled:
        return quiet()
    if not sys.stdout.isatty():
        return LogLines()
    return progress(transient=transient)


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
