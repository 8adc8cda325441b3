"""`bevbuild import-logs SRC --format semantickitti|carla`: a recorded sequence into logs/."""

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


def register(app: typer.Typer) -> None:
    @app.command("import-logs", rich_help_panel="Stages")
    def import_logs(
        ctx: typer.Context,
        src: Annotated[
            Path,
            typer.Argument(
                help="One sequence's folder: sequences/NN (SemanticKITTI) or a CARLA recording."
            ),
        ],
        fmt: Annotated[
            LogFormat, typer.Option("--format", "-f", help="Layout of SRC.", case_sensitive=False)
        ],
        sequence: Annotated[
            str | None,
            typer.Option("--sequence", "-s", help="Name under WORKSPACE/logs/ (default: SRC's)."),
        ] = None,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Import a recorded sequence into WORKSPACE/logs/<sequence>/.

        Reads SemanticKITTI (sequences/NN) or a CARLA semantic-LiDAR recording
        frame by frame into bevbuild-log/1. KITTI camera poses become LiDAR
        poses (Tr⁻¹·P·Tr); CARLA's left-handed coordinates become right-handed
        (y → −y, pitch → −pitch, yaw → −yaw). Labels go through the
        semantickitti or carla taxonomy; an unknown label is an error unless
        the recipe says \\[import] unknown_labels = "unlabeled".
        Layouts and what maps to what: docs/importing.md.

        [bold]Examples[/bold]

          bevbuild -p semantickitti import-logs kitti/sequences/08 -f semantickitti
          bevbuild import-logs recordings/town04 --format carla -s town04-eval
          bevbuild validate workspace/logs/08
        """
        import warnings

        from ..importers import ImportLogsWarning
        from ..importers import import_logs as run_import
        from ..lock import hold

        ws, recipe = resolve(ctx, workspace, pipeline)
        hold(ctx, ws, ws.logs)  # one writer per workspace (bevbuild/lock.py)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ImportLogsWarning)
            summary = run_import(ws, recipe, src, fmt.value, sequence=sequence, progress=not quiet)
        for w in caught:
            if issubclass(w.category, ImportLogsWarning):
                typer.echo(f"warning: {w.message}", err=True)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)

        from rich.table import Table

        table = Table(
            title=f"imported {summary['sequence']} ({summary['format']})", show_header=False
        )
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
