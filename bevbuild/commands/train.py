"""`bevbuild train`: the reference HVAE on WORKSPACE/bev/train.zarr."""

from __future__ import annotations

from typing import Annotated

import typer

from . import PipelineOpt, QuietOpt, WorkspaceOpt, console, resolve

ORDER = 40


def register(app: typer.Typer) -> None:
    @app.command("train", rich_help_panel="Pipeline")
    def train_cmd(
        ctx: typer.Context,
        model_config: Annotated[
            str | None,
            typer.Option("--model-config", help="paper | small | tiny (default: the recipe's)."),
        ] = None,
        steps: Annotated[
            int | None,
            typer.Option("--steps", min=1, help="Total steps to reach (a resume continues)."),
        ] = None,
        minutes: Annotated[
            float | None,
            typer.Option("--minutes", min=0.01, help="Stop this run after this much wall time."),
        ] = None,
        resume: Annotated[
            bool,
            typer.Option(
                "--resume",
                help="Continue exactly from the checkpoint (an interrupted run's, else the"
                " model's); without one, say so and start from step 0.",
            ),
        ] = False,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Train the reference HVAE (VDVAE with a posterior-matching encoder,
        paper §4) on WORKSPACE/bev/train.zarr, into WORKSPACE/models/NAME/
        (NAME: the recipe's \\[model] name).

        Writes checkpoint.pt (atomically, every \\[train] checkpoint_every
        steps and at the end), model.json, recipe.toml, log.jsonl (per step:
        ELBO, cosine distance, both KL terms, gradient norm, skipped) and
        curves.png. CUDA with bf16 autocast when present. Without --steps and
        --minutes, the recipe's \\[train] limits apply, then the config's.

        On several GPUs (or CPU processes), start it with torchrun: DDP with
        the config's batch size as the global batch, split over the
        processes; rank 0 writes the files and prints.

        [bold]Examples[/bold]

          bevbuild train
          bevbuild train --minutes 8
          bevbuild train --model-config tiny --steps 200
          bevbuild train --steps 5000 --resume
          bevbuild --pipeline paper train
          torchrun --standalone --nproc_per_node 4 -m bevbuild.cli train
        """
        from ..lock import hold
        from ..model.ddp import is_main_process
        from ..model.train import train

        ws, recipe = resolve(ctx, workspace, pipeline)
        if is_main_process():  # under torchrun rank 0 writes, and locks, for all
            hold(ctx, ws, ws.model(recipe.model.name).parent)
        out_dir = train(
            ws,
            recipe,
            model_config=model_config,
            steps=steps,
            minutes=minutes,
            resume=resume,
            progress=not quiet,
        )
        if is_main_process():  # under torchrun, rank 0 speaks for all
            summary(ws, recipe, out_dir, console())


def summary(ws, recipe, model_dir, out) -> None:
    """What `train` prints when it finished (`bevbuild run` too): the model's table."""
    import json

    from rich.table import Table

    meta = json.loads((model_dir / "model.json").read_text())
    last = meta.get("last", {})
    table = Table(title=f"model {model_dir}", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    rows = [
        ("config", meta["config"]["name"]),
        ("steps", str(meta["step"])),
        ("minutes", f"{meta['train_minutes']:.2f}"),
        ("skipped", f"{meta['skipped']} ({meta['skip_rate']:.1%})"),
        ("device", meta["device"]),
    ]
    for key in ("loss", "elbo", "cos_distance", "kl_prior", "kl_pm", "grad_norm"):
        if last.get(key) is not None:
            rows.append((f"last {key}", f"{last[key]:.5g}"))
    rows.append(("model hash", meta["model_hash"]))
    for row in rows:
        table.add_row(*row)
    out.print(table)
