"""What the stage shows: progress bars per phase, the odometry and dataset tables, and the
warning when odometry fell back to ground truth."""

from __future__ import annotations

import contextlib

from .odometry import odometry_fallback


class Bars:
    """Progress bars, one a phase (the frames of its jobs), shown together while `showing()`:
    `add(phase, title, n)` adds n frames to a phase's total (its bar appears with the first),
    `advance(phase, n)` counts n done; nothing is shown when not `enabled`."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._shown = None
        self._bars: dict[str, tuple[int, int]] = {}  # phase -> (rich task id, total)

    @contextlib.contextmanager
    def showing(self):
        if not self.enabled:
            yield self
            return
        from ..progress import bar

        with bar() as shown:
            self._shown = shown
            try:
                yield self
            finally:
                self._shown = None

    def add(self, phase: str, title: str, frames: int) -> None:
        if self._shown is None:
            return
        if phase in self._bars:
            task, total = self._bars[phase]
            self._shown.update(task, total=total + frames)
        else:
            task, total = self._shown.add_task(title, total=frames), 0
        self._bars[phase] = (task, total + frames)

    def advance(self, phase: str, n: int) -> None:
        if self._shown is not None and phase in self._bars:
            self._shown.advance(self._bars[phase][0], n)


def warn_fallback(entries: dict[str, dict]) -> None:
    """Say on stderr, whatever the progress setting, which sequences fell back to ground truth:
    a dataset built from them was not built by the pipeline's odometry."""
    names = odometry_fallback(entries)
    if not names:
        return
    from ..progress import warn

    worst = ", ".join(f"{n} ({entries[n]['rel_translation_pct']:.2f} %)" for n in names)
    warn(
        f"odometry fell back to ground-truth poses for {len(names)} sequence(s): {worst}; the"
        " datasets record them in attribute `odometry_fallback`",
        colour="red",
    )


def print_tables(result: dict) -> None:
    """The odometry table, the datasets table and what was kept from a cut-off run, from
    `accumulate()`'s result."""
    from rich.table import Table

    from ..progress import console as results_console

    console = results_console()  # piped output gets room for the whole table

    def fmt(v, spec=".3f"):
        return "—" if v is None else format(v, spec)

    methods = sorted({e["method"] for e in result["odometry"].values()})
    table = Table(title=f"odometry: {', '.join(methods)} (errors against ground truth)")
    table.add_column("sequence", no_wrap=True)
    table.add_column("poses used", no_wrap=True)
    for col in ("frames", "path m", "ATE m", "trans %", "rot °/100m", "fps"):
        table.add_column(col, justify="right", no_wrap=True)
    for name, e in result["odometry"].items():
        used = f"[red]{e['used']}[/] (flagged)" if e["flagged"] else e["used"]
        table.add_row(
            name,
            used,
            str(e["frames"]),
            fmt(e["path_length_m"], ".0f"),
            fmt(e["ate_rmse_m"], ".2f"),
            fmt(e["rel_translation_pct"], ".2f"),
            fmt(e["rel_rotation_deg_per_100m"], ".2f"),
            fmt(e["frames_per_s"], ".0f"),
        )
    console.print(table)
    table = Table(title=f"datasets ({result['seconds']:.1f} s)")
    for col in ("split", "sequences", "samples", "MB", "path"):
        table.add_column(col, justify="right" if col in ("samples", "MB") else "left")
    for split, s in result["splits"].items():
        table.add_row(
            split,
            ", ".join(s["sequences"]) or "—",
            str(s["samples"]),
            f"{s['bytes'] / 1e6:.1f}",
            s["path"],
        )
    console.print(table)
    resumed = result.get("resumed") or {}
    if resumed.get("odometry") or resumed.get("accumulate"):
        console.print(
            f"kept from the run that was cut off: odometry of {len(resumed['odometry'])}, "
            f"accumulation of {len(resumed['accumulate'])} sequence(s)"
        )
