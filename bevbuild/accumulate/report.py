"""What the stage shows: progress bars per phase, the odometry and dataset tables, and the
warning when odometry fell back to ground truth."""

from __future__ import annotations

import contextlib

from .odometry_phase import odometry_fallback


class Bars:
    """Progress bars per phase (frames of every sequence), or nothing."""

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def phase(self, title: str, frames: dict[str, int]):
        """A context yielding `on_progress(index, n)` (n frames more done), or None."""
        if not self.enabled:
            return contextlib.nullcontext(None)

        @contextlib.contextmanager
        def run():
            from ..progress import bar

            with bar() as shown:
                task = shown.add_task(title, total=sum(frames.values()))
                yield lambda index, n: shown.advance(task, n)

        return run()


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
