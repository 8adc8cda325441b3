"""`bevbuild view TARGET`: a log or a dataset in the rerun viewer, or saved as an .rrd file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, resolve

ORDER = 76


def register(app: typer.Typer) -> None:
    @app.command(rich_help_panel="Inspect")
    def view(
        ctx: typer.Context,
        target: Annotated[
            Path,
            typer.Argument(
                help="A log (workspace/logs/NAME), a dataset (workspace/bev/S.zarr) or a "
                "report (workspace/reports/NAME)."
            ),
        ],
        save: Annotated[
            Path | None,
            typer.Option("--save", help="Write the recording to this .rrd file (no viewer)."),
        ] = None,
        every: Annotated[
            int, typer.Option("--every", min=1, help="Log: every N-th sweep only.")
        ] = 1,
        poses: Annotated[
            str | None,
            typer.Option(
                "--poses", help="Log: also the trajectory estimated by kiss-icp or open3d."
            ),
        ] = None,
        samples: Annotated[
            str | None,
            typer.Option("--samples", help="Dataset: sample indices, e.g. 0,5,9 (default all)."),
        ] = None,
        predictor: Annotated[
            str | None,
            typer.Option(
                "--predictor",
                help="Dataset: also draws of this predictor (present, nearest, jitter, an entry "
                "point or module:attr), or of a trained model: models/NAME.",
            ),
        ] = None,
        draws: Annotated[
            int, typer.Option("--draws", "-n", min=1, help="Draws a sample (with --predictor).")
        ] = 4,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Look at a log, a dataset or a report in the rerun viewer (the extra `view`).

        A log: every sweep's points in the world, coloured by class, over time, with the
        sensor's pose and its trajectory (ground truth, and with [bold]--poses[/bold] the
        accumulate stage's odometry estimate). A dataset: x and x* of each sample as class
        images (and with [bold]--predictor[/bold] its draws), with the taxonomy's legend.
        A report: the samples it scored, with as many draws of its predictor.
        [bold]--save FILE.rrd[/bold] writes a recording without a display (open it later
        with `rerun FILE.rrd`); otherwise a viewer is spawned. docs/viewing.md.

        [bold]Examples[/bold]

          bevbuild view workspace/logs/08 --every 5
          bevbuild view workspace/logs/town-a --poses kiss-icp --save town-a.rrd
          bevbuild view workspace/bev/urban.zarr --samples 0,10,20 --predictor nearest
          bevbuild view workspace/bev/urban.zarr --predictor workspace/models/hvae -n 8
          bevbuild view workspace/reports/hvae --save report.rrd
        """
        from .. import viewer
        from ..errors import BevbuildError
        from ..recipe import ODOMETRY_METHODS
        from ..taxonomy import Taxonomy

        ws, _ = resolve(ctx, workspace, pipeline)
        viewer.rerun()  # installed? one line if not, before anything is read
        if save is not None and save.is_dir():
            raise BevbuildError("is a folder; give the recording's path (--save FILE.rrd)", save)
        if (target / "meta.json").is_file():
            from ..logs import LogReader

            log = LogReader(target)
            tax = Taxonomy.load(log.taxonomy)
            estimate = None
            if poses is not None:
                if poses not in ODOMETRY_METHODS or poses == "gt":
                    raise BevbuildError(f"--poses {poses!r}: kiss-icp or open3d", target)
                estimate = viewer.estimated_poses(target, poses, tax)
            rec = viewer.open_recording(save, log.sequence)
            n = viewer.record_log(rec, log, tax, every=every, estimate=estimate)
            what = f"{n} sweeps of {log.sequence}"
        elif (target / "results.json").is_file():
            from ..workspace import Workspace

            if target.resolve().parent.name == "reports":  # the report's own workspace
                ws = Workspace(target.resolve().parent.parent)
            rec = viewer.open_recording(save, target.name)
            n = viewer.record_report(rec, target, ws)
            what = f"{n} samples of report {target.name}"
        else:
            from ..dataset import open_dataset
            from ..sample_figure import dataset_taxonomy

            store = open_dataset(target)
            tax = dataset_taxonomy(store)
            if tax is None:
                raise BevbuildError(
                    f"taxonomy {store.attrs.get('taxonomy')!r} is not installed", target
                )
            indices = _indices(samples, len(store), target)
            model = viewer.predictor_of(predictor, ws) if predictor else None
            rec = viewer.open_recording(save, target.stem)
            n = viewer.record_dataset(rec, store, tax, indices, model, draws if model else 0)
            what = f"{n} samples of {target.name}"
        rec.flush()
        if save is not None:
            rec.disconnect()
            typer.echo(f"{save}: {what}")
        else:
            typer.echo(f"sent {what} to the viewer")


def _indices(text: str | None, size: int, where: Path) -> list[int]:
    from ..errors import BevbuildError

    if text is None:
        return list(range(size))
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BevbuildError(f"--samples {text!r}: comma-separated indices", where) from None
    for i in out:
        if not 0 <= i < size:
            raise BevbuildError(f"sample {i} out of range (the dataset has {size})", where)
    return out
