"""`bevbuild import-logs SRC --format semantickitti|carla|nuscenes`: recorded sequences into
logs/, one sequence's folder or a dataset's whole tree."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from ..log_sources import FORMATS
from . import PipelineOpt, QuietOpt, WorkspaceOpt, console, resolve

ORDER = 15


# The formats of the importer registry (bevbuild/log_sources.py), as Typer's choices.
LogFormat = StrEnum("LogFormat", {fmt: fmt for fmt in FORMATS})


def _names(text: str | None) -> list[str] | None:
    """`00,01, 08` -> ['00', '01', '08'] (None: every sequence)."""
    if text is None:
        return None
    return [n.strip() for n in text.split(",") if n.strip()]


def register(app: typer.Typer) -> None:
    @app.command("import-logs", rich_help_panel="Stages")
    def import_logs(
        ctx: typer.Context,
        src: Annotated[
            Path,
            typer.Argument(
                help="A sequence's folder (sequences/NN, a CARLA recording) or a dataset's "
                "root (SemanticKITTI: every sequences/NN; nuScenes: every scene)."
            ),
        ],
        fmt: Annotated[
            LogFormat, typer.Option("--format", "-f", help="Layout of SRC.", case_sensitive=False)
        ],
        sequence: Annotated[
            str | None,
            typer.Option(
                "--sequence", "-s", help="Name under WORKSPACE/logs/ of the one sequence imported."
            ),
        ] = None,
        sequences: Annotated[
            str | None,
            typer.Option(
                "--sequences",
                "--scenes",
                help="Only these, comma-separated: SemanticKITTI sequences (00,01) or nuScenes "
                "scenes (scene-0061,scene-0103).",
            ),
        ] = None,
        force: Annotated[
            bool, typer.Option("--force", help="Re-import sequences already imported.")
        ] = False,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Import recorded sequences into WORKSPACE/logs/<sequence>/.

        Reads SemanticKITTI (sequences/NN, or the whole tree), CARLA semantic-LiDAR
        recordings or nuScenes-lidarseg (every scene's labelled key frames) frame by
        frame into bevbuild-log/1, under one progress bar. KITTI camera poses become
        LiDAR poses (Tr⁻¹·P·Tr); CARLA's left-handed coordinates become right-handed
        (y → −y, pitch → −pitch, yaw → −yaw); nuScenes poses are ego_pose ·
        calibrated_sensor. Labels go through the semantickitti, carla or nuscenes
        taxonomy; an unknown label is an error unless the recipe says
        \\[import] unknown_labels = "unlabeled". A sequence already imported from the
        same files is kept, so an interrupted import resumes (--force redoes it).
        Layouts and what maps to what: docs/importing.md.

        [bold]Examples[/bold]

          bevbuild -p semantickitti import-logs kitti/sequences/08 -f semantickitti
          bevbuild -p semantickitti import-logs kitti/dataset -f semantickitti --sequences 00,08
          bevbuild -p nuscenes import-logs /data/nuscenes -f nuscenes
          bevbuild import-logs recordings/town04 --format carla -s town04-eval
          bevbuild validate workspace/logs/08
        """
        import warnings

        from ..importers import ImportLogsWarning, import_tree
        from ..lock import hold

        ws, recipe = resolve(ctx, workspace, pipeline)
        hold(ctx, ws, ws.logs)  # one writer per workspace (bevbuild/lock.py)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ImportLogsWarning)
            result = import_tree(
                ws,
                recipe,
                src,
                fmt.value,
                names=_names(sequences),
                sequence=sequence,
                force=force,
                progress=not quiet,
            )
        for w in caught:
            if issubclass(w.category, ImportLogsWarning):
                typer.echo(f"warning: {w.message}", err=True)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if len(result["sequences"]) == 1:
            _print_summary(result["sequences"][0])
        elif result["sequences"]:
            _print_summaries(result["sequences"], fmt.value, result["seconds"])
        if result["kept"]:
            kept = ", ".join(result["kept"])
            typer.echo(f"kept (already imported from the same files; --force redoes): {kept}")


def _print_summaries(summaries: list[dict], fmt: str, seconds: float) -> None:
    """One row a sequence (a tree's import), and the totals."""
    from rich.table import Table

    frames = sum(s["frames"] for s in summaries)
    table = Table(
        title=f"imported {len(summaries)} sequences ({fmt}), {frames:,} frames in {seconds:.1f} s"
    )
    for col in ("sequence", "frames", "points", "labelled", "duration", "distance"):
        table.add_column(col, justify="left" if col == "sequence" else "right")
    for s in summaries:
        table.add_row(
            s["sequence"],
            f"{s['frames']:,}",
            f"{s['points']:,}",
            "yes" if s["labelled"] else "no",
            f"{s['duration_s']:.1f} s",
            f"{s['distance_m']:.1f} m",
        )
    console().print(table)


def _print_summary(summary: dict) -> None:
    from rich.table import Table

    table = Table(title=f"imported {summary['sequence']} ({summary['format']})", show_header=False)
    table.add_column("what")
    table.add_column("value", justify="right")
    rows = [
        ("frames", f"{summary['frames']:,}"),
        ("points", f"{summary['points']:,}"),
        ("labelled", "yes" if summary["labelled"] else "no (odometry only)"),
        ("unknown labels → unlabeled", f"{summary['unknown_mapped']:,}"),
        ("duration", f"{summary['duration_s']:.1f} s"),
        ("distance travelled", f"{summary['distance_m']:.1f} m"),
        ("written to", summary["path"]),
        ("took", f"{summary['seconds']:.1f} s"),
    ]
    for key, value in rows:
        table.add_row(key, value)
    console().print(table)
