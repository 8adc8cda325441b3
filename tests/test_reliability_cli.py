"""What the CLI prints reaches a log whole: rich tables are not cut at 80 columns when the
output is not a terminal."""

from __future__ import annotations

from rich.table import Table

from bevbuild.commands import console


def test_a_wide_table_reaches_a_log_whole(capsys):
    cells = [f"{v:.2f}" for v in (94.33, 92.75, 21.02, 22.99, 51.39, 60.49, 34.91, 44.36)]
    table = Table(title="urban: IoU (%) best of n")
    for name in ("query", "mask", *(f"n = {2**i}" for i in range(6)), "present", "nearest"):
        table.add_column(name, justify="right")
    table.add_row("road marking", "Unobs.", *cells)
    console().print(table)  # capsys: stdout is not a terminal
    out = capsys.readouterr().out
    width = max(len(line) for line in out.splitlines())
    assert width > 80  # the table needs more than a terminal's default
    assert "…" not in out
    row = next(line for line in out.splitlines() if "road marking" in line)
    assert [c.strip() for c in row.strip("│ ").split("│")][2:] == cells
    assert "nearest" in out and "n = 32" in out


def test_the_stage_tables_reach_a_log_whole(capsys):
    """generate-world's and accumulate's own closing tables print through the same console:
    a label histogram or an odometry row is not wrapped at 80 columns in a log."""
    from bevbuild.world.generate import print_summary

    labels = {name: 200 for name in ("road", "guard rail", "terrain", "vegetation", "fence")}
    print_summary(
        [
            {
                "sequence": "highway-eval",
                "scenario": "highway",
                "frames": 300,
                "points": 1000,
                "distance_m": 688.0,
                "labels": labels,
                "seconds": 6.6,
            }
        ]
    )
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if "highway-eval" in line)
    assert "road 20 guard rail 20 terrain 20 vegetation 20 fence 20" in row  # one line


def test_a_long_warning_is_one_line_in_a_log(capsys):
    from bevbuild.progress import warn

    names = ", ".join(f"town-{i:03d}" for i in range(12))
    warn(f"odometry fell back to ground-truth poses for {names}")
    err = capsys.readouterr().err  # stderr is not a terminal
    assert err.strip().splitlines() == [
        f"warning: odometry fell back to ground-truth poses for {names}"
    ]
