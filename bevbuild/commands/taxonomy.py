"""`bevbuild taxonomy show|embed|query`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import PipelineOpt, WorkspaceOpt, console, free_text_note, resolve

ORDER = 70

tax_app = typer.Typer(
    help="Taxonomy tables, their term embeddings, and open-vocabulary queries.",
    no_args_is_help=True,
    rich_markup_mode="rich",
)


@tax_app.command("show")
def show(
    name: Annotated[str, typer.Argument(help="Shipped taxonomy name or a .toml path.")] = "carla",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """A table of id, name and the three levels.

    [bold]Examples[/bold]

      bevbuild taxonomy show carla
      bevbuild taxonomy show semantickitti --json
    """
    import json

    from ..taxonomy import Taxonomy

    tax = Taxonomy.load(name)
    if as_json:
        rows = [{"id": c.id, "name": c.name, "levels": list(c.levels)} for c in tax.classes]
        typer.echo(json.dumps(rows, indent=2))
        return
    from rich.table import Table

    table = Table(title=f"taxonomy {tax.name} ({len(tax)} classes, {tax.embedding_model})")
    for col in ("id", "name", "level 1", "level 2", "level 3"):
        table.add_column(col, justify="right" if col == "id" else "left")
    for c in tax.classes:
        r, g, b = c.color
        table.add_row(str(c.id), f"[rgb({r},{g},{b})]■[/] {c.name}", *c.levels)
    console().print(table)


@tax_app.command("embed")
def embed(
    name: Annotated[str, typer.Argument(help="Shipped taxonomy name or a .toml path.")] = "carla",
    model: Annotated[
        str, typer.Option("--model", help="sentence-transformers model name or path (offline).")
    ] = "all-MiniLM-L6-v2",
    out: Annotated[
        Path | None, typer.Option("--out", help="Output .npz (default: beside the table).")
    ] = None,
) -> None:
    """Recompute the term embeddings with any sentence-transformers model available offline.

    Point a recipe's `embeddings = "PATH"` at the result to build datasets with it.

    [bold]Examples[/bold]

      bevbuild taxonomy embed carla --model all-MiniLM-L6-v2
      bevbuild taxonomy embed carla --model /models/all-mpnet-base-v2 --out mpnet.npz
    """
    import tomllib

    from ..errors import BevbuildError
    from ..resources import taxonomy_dir
    from ..taxonomy import Taxonomy, TaxonomyClass

    path = Path(name) if Path(name).is_file() else taxonomy_dir() / f"{name}.toml"
    if not path.is_file():
        raise BevbuildError("no such taxonomy", name)
    data = tomllib.loads(path.read_text())
    classes = [
        TaxonomyClass(c["id"], c["name"], tuple(c["levels"]), tuple(c.get("color", (0, 0, 0))))
        for c in data["classes"]
    ]
    tax = Taxonomy(str(data.get("name", path.stem)), classes, path.resolve())
    written = tax.compute_embeddings(model, out)
    typer.echo(f"{written}: {len(tax.terms())} terms, D = {tax.dim}, model {model}")


@tax_app.command("query")
def query(
    ctx: typer.Context,
    text: Annotated[str, typer.Argument(help="A taxonomy term or any free text.")],
    name: Annotated[str | None, typer.Option("--taxonomy", help="Default: the recipe's.")] = None,
    free_text: Annotated[
        bool, typer.Option("--text", help="TEXT is free text even where it is near a term.")
    ] = False,
    workspace: WorkspaceOpt = None,
    pipeline: PipelineOpt = None,
) -> None:
    """Cosine similarity of TEXT to every class embedding h*, best first.

    Free text is embedded with the taxonomy's embedding model (loaded from disk); text
    near a taxonomy term (`roadd`) is refused with the term unless [bold]--text[/bold]. Where
    WORKSPACE/thresholds.json has a threshold for TEXT, classes above it are marked members.

    [bold]Examples[/bold]

      bevbuild taxonomy query road
      bevbuild taxonomy query "zebra crossing"
      bevbuild taxonomy query --text "roads"
    """

    import numpy as np
    from rich.table import Table

    from ..taxonomy import Taxonomy

    ws, recipe = resolve(ctx, workspace, pipeline)
    tax = Taxonomy.load(name or recipe.taxonomy, None if name else recipe.embeddings)
    note = free_text_note(tax, text, free_text, "TEXT")
    if note is not None:
        typer.echo(f"note: {note}", err=True)
    q = tax.query_embedding(text)
    sims = tax.embedding_table @ q
    tau = None
    if ws.thresholds.is_file():
        from ..thresholds_file import read_thresholds

        tau = read_thresholds(ws.thresholds).tau(text)  # an invalid file: a one-line error
    members = tax.membership(text)
    title = f"similarity to {text!r}" + (f" (τ = {tau:.4f})" if tau is not None else "")
    table = Table(title=title)
    table.add_column("id", justify="right")
    table.add_column("class")
    table.add_column("cos", justify="right")
    table.add_column("taxonomy member")
    if tau is not None:
        table.add_column("above τ")
    for i in np.argsort(-sims):
        c = tax.classes[i]
        row = [str(c.id), c.name, f"{sims[i]:.4f}", "yes" if members[i] else ""]
        if tau is not None:
            row.append("[green]member[/]" if sims[i] > tau else "")
        table.add_row(*row)
    console().print(table)


def register(app: typer.Typer) -> None:
    app.add_typer(tax_app, name="taxonomy", rich_help_panel="Inspect")
