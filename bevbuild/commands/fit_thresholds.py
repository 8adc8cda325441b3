"""`bevbuild fit-thresholds`: sufficient-similarity thresholds τ_q by logistic regression."""

from __future__ import annotations

from typing import Annotated

import typer

from ..recipe_docs import help_for
from . import PipelineOpt, QuietOpt, WorkspaceOpt, console, resolve
from ._context import check_terms

ORDER = 30


def threshold_table(result: dict):
    """The rich table of a thresholds.json."""
    from rich.table import Table

    ds = result.get("dataset", {})
    title = (
        f"sufficient-similarity thresholds ({result.get('embedding_model')}, split"
        f" {ds.get('split')!r}, member fraction {result.get('member_fraction')})"
    )
    table = Table(title=title)
    for col in ("query", "τ", "w", "b", "pos", "neg", "bal. acc.", "F1", "AUC"):
        table.add_column(col, justify="left" if col == "query" else "right")
    for q, f in result["queries"].items():
        table.add_row(
            q,
            f"{f['tau']:.4f}",
            f"{f['w']:.2f}",
            f"{f['b']:.2f}",
            f"{f['n_pos']:,}",
            f"{f['n_neg']:,}",
            f"{f['balanced_accuracy']:.3f}",
            f"{f['f1']:.3f}",
            f"{f['auc']:.3f}",
        )
    for q, why in result.get("skipped", {}).items():
        table.add_row(q, "—", "", "", "", "", "", "", "", style="dim")
        table.caption = (table.caption or "") + f"{q}: not fit, {why}. "
    return table


def register(app: typer.Typer) -> None:
    @app.command("fit-thresholds", rich_help_panel="Stages")
    def fit_thresholds_cmd(
        ctx: typer.Context,
        split: Annotated[
            str | None, typer.Option("--split", help=help_for("thresholds", "split"))
        ] = None,
        queries: Annotated[
            str | None,
            typer.Option(
                "--queries",
                help=help_for("thresholds", "queries", "Comma-separated taxonomy terms"),
            ),
        ] = None,
        quiet: QuietOpt = False,
        workspace: WorkspaceOpt = None,
        pipeline: PipelineOpt = None,
    ) -> None:
        """Fit a sufficient-similarity threshold τ per query (paper eq. 36, Appendix B).

        For each query a one-feature logistic regression on cos(cell embedding, query
        embedding) over the cells observed in x* of the split, labelled by taxonomy
        membership (a cell is a member when at least `member_fraction` of its points are in
        member classes), with balanced class weights. τ = −b/w. Writes
        WORKSPACE/thresholds.json and a histogram PNG per query in WORKSPACE/figures/thresholds/.

        [bold]Examples[/bold]

          bevbuild fit-thresholds
          bevbuild fit-thresholds --split train --queries "road,road marking,sidewalk"
          bevbuild -w /data/ws -p paper fit-thresholds
        """
        from ..lock import hold
        from ..thresholds import fit_thresholds

        ws, recipe = resolve(ctx, workspace, pipeline)
        names = None
        if queries is not None:
            names = [q.strip() for q in queries.split(",") if q.strip()]
            check_terms(names, recipe, "--queries")
        hold(ctx, ws, ws.root, ws.figures)  # before the fit, not after it (bevbuild/lock.py)
        result = fit_thresholds(ws, recipe, split=split, queries=names, progress=not quiet)
        summary(ws, recipe, result, console())


def summary(ws, recipe, result: dict, out) -> None:
    """What `fit-thresholds` prints (`bevbuild run` too): the table with each query left
    unfit and its reason, and a warning on stderr for each the benchmark scores, which it
    cannot score without τ."""
    from rich.markup import escape

    from ..progress import warn

    out.print(threshold_table(result))
    scored = {normalise(q) for q in recipe.benchmark.queries}
    for q, why in result.get("skipped", {}).items():
        if normalise(q) in scored:
            warn(escape(f"{q!r} not fit ({why}); `benchmark` scores it ([benchmark] queries)"
                        " and stops without its τ"))  # fmt: skip
    out.print(f"wrote {ws.thresholds} and {ws.figures / 'thresholds'}/", markup=False)


def normalise(term: str) -> str:
    from ..taxonomy import normalise_term

    return normalise_term(term)
