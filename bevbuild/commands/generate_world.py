"""`bevbuild generate-world`: procedural sequences into WORKSPACE/logs/ (bevbuild-log/1)."""

from __future__ import annotations

from typing import Annotated

import typer

from ..recipe_docs import help_for
from . import PipelineOpt, WorkspaceOpt, resolve
from ._options import ExecutorOpt, RayAddressOpt, WorkersOpt, executor_choice

ORDER = 10


def register(app: typer.Typer) -> None:
    @app.command("generate-world", rich_help_panel="Stages")
    def generate_world(
        ctx: typer.Context,
        scenario: Annotated[
            str | None,
            typer.Option(
                "--scenario",
                help="town | highway | merge | intersection | roundabout | racetrack | exit. "
                "Given (or --seed), build --sequences new sequences of it instead of the recipe's.",
            ),
        ] = None,
        sequences: Annotated[
            int | None,
            typer.Option(
                "--sequences",
                min=1,
                help="How many: the recipe's first N, or N new ones with --scenario/--seed.",
            ),
        ] = None,
        frames: Annotated[
            int | None,
            typer.Option("--frames", min=1, help=help_for("world.sequences", "frames")),
        ] = None,
        seed: Annotated[
            int | None,
            typer.Option("--seed", help="Seed of the first new sequence; the next ones count up."),
        ] = None,
        workers: WorkersOpt = None,
        executor: ExecutorOpt = None,
        ray_address: RayAddressOpt = None,
        force: Annotated[
            bool,
            typer.Option("--force", help="Regenerate sequences whose log is already complete."),
        ] = False,
        quiet: Annotated[
            bool, typer.Option("--quiet", "-q", help="No progress bar or table.")
        ] = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Drive through procedural road worlds with a semantic LiDAR: WORKSPACE/logs/<sequence>/.

        Road networks come from highway-env (its merge, intersection, roundabout, racetrack
        and exit scenarios, a procedural [bold]town[/bold] and a procedural
        [bold]highway[/bold]); the 3D world around them carries CARLA's semantic tags; a
        ray-cast spinning LiDAR (the recipe's \\[world.sensor]) records a sweep per step at
        10 Hz with the ground-truth pose. Without options the recipe's \\[\\[world.sequences]]
        are built; same seed, same bytes. A top-down map of each world with the ego path is
        written to logs/<sequence>/topdown.png. A sequence whose log is already complete
        (same spec, same sensor) is kept, so a rerun after an interruption builds only what is
        missing. Details: docs/world.md.

        [bold]Examples[/bold]

          bevbuild generate-world
          bevbuild generate-world --sequences 2 --frames 100
          bevbuild generate-world --scenario highway --seed 7 --frames 600
          bevbuild generate-world --scenario town --sequences 4 --seed 10 --workers 2
          bevbuild generate-world --executor ray --ray-address 10.0.0.1:6379
          bevbuild validate workspace/logs/town-010
        """
        from ..errors import BevbuildError
        from ..lock import hold
        from ..recipe import SCENARIOS, SequenceSpec
        from ..world import generate_world as run
        from ..world.generate import default_sequences

        ws, recipe = resolve(ctx, workspace, pipeline)
        if scenario is not None and scenario not in SCENARIOS:
            raise BevbuildError(
                f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})", "--scenario"
            )
        if scenario is not None or seed is not None:
            kind = scenario or "town"
            first = recipe.seed if seed is None else seed
            specs = [
                SequenceSpec(name=f"{kind}-{first + i:03d}", scenario=kind, seed=first + i)
                for i in range(sequences or 1)
            ]
        else:
            specs = default_sequences(recipe)
            if sequences is not None:
                if sequences > len(specs):
                    raise BevbuildError(
                        f"the recipe has {len(specs)} sequence(s), not {sequences}; "
                        "use --scenario or --seed for new ones",
                        "--sequences",
                    )
                specs = specs[:sequences]
        if frames is not None:
            specs = [s.model_copy(update={"frames": frames}) for s in specs]
        hold(ctx, ws, ws.logs)  # one writer per workspace (bevbuild/lock.py), after the checks
        run(
            ws,
            recipe,
            sequences=specs,
            workers=workers,
            executor=executor_choice(executor, ray_address),
            ray_address=ray_address,
            force=force,
            progress=not quiet,
        )
