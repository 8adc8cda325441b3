"""generate-world's closing table."""

from __future__ import annotations


def print_summary(results: list[dict]) -> None:
    """The closing table: frames, points, distance, label histogram and seconds per sequence
    ("kept": a complete log from an earlier run)."""
    from rich.table import Table

    from ..progress import console

    table = Table(title="generate-world", title_justify="left")
    table.add_column("sequence")
    table.add_column("scenario")
    for col in ("frames", "points", "metres"):
        table.add_column(col, justify="right")
    table.add_column("labels, % of points", ratio=1)
    table.add_column("s", justify="right")
    for r in results:
        total = max(1, r["points"])
        top = sorted(r["labels"].items(), key=lambda kv: -kv[1])
        hist = " ".join(f"{k} {100 * v / total:.0f}" for k, v in top[:6])
        if len(top) > 6:
            hist += f" +{len(top) - 6}"
        table.add_row(
            r["sequence"], r["scenario"], str(r["frames"]), f"{r['points']:,}",
            f"{r['distance_m']:.0f}", hist, "kept" if r.get("kept") else f"{r['seconds']:.1f}",
        )  # fmt: skip
    console().print(table)
