"""What every command reads first: the global options, the workspace and the parsed recipe of
this invocation, and the console results are printed to."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace


@dataclass
class Globals:
    workspace: Path
    pipeline: str


def resolve(
    ctx: typer.Context, workspace: Path | None = None, pipeline: str | None = None
) -> tuple[Workspace, Recipe]:
    """The workspace and the parsed recipe of this invocation."""
    from ..recipe import load_recipe
    from ..workspace import Workspace

    g: Globals | None = ctx.find_object(Globals)
    ws = workspace or (g.workspace if g else Path("workspace"))
    recipe = load_recipe(pipeline or (g.pipeline if g else "quickstart"))
    return Workspace(ws), recipe


def console():
    """The console commands print results to (bevbuild.progress.console: whole tables in logs)."""
    from ..progress import console as results_console

    return results_console()


def nearest_term(tax, text: str) -> str | None:
    """The taxonomy term a mistyped `text` most likely meant (case and spacing ignored)."""
    from ..recipe import nearest
    from ..taxonomy import normalise_term

    terms = {normalise_term(t): t for t in tax.terms()}
    return terms.get(nearest(normalise_term(text), terms) or "")


def free_text_note(tax, text: str, free_text: bool, option: str = "--query") -> str | None:
    """How `text` is queried: None for a taxonomy term; for other text a note saying it is
    free text. A near miss of a term (`roadd`) is refused with the term unless `free_text`
    (--text) asks for the text as it is, so a typo does not become a free-text query."""
    from ..errors import BevbuildError

    if tax.is_term(text):
        return None
    near = nearest_term(tax, text)
    if near is not None and not free_text:
        raise BevbuildError(
            f"{text!r} is not a term of taxonomy {tax.name!r} (did you mean {near!r}?); "
            "--text queries it as free text",
            option,
        )
    return f"{text!r} is free text, not a taxonomy term: embedded with {tax.embedding_model}"


def check_terms(queries: list[str], recipe, where: str, typos_only: bool = False) -> None:
    """Each query of a threshold fit or a benchmark must be a term of the recipe's taxonomy
    (membership labels exist only for terms); a near miss names the term meant. With
    `typos_only`, only near misses are refused, and a taxonomy that does not load is left to
    the stage that reads it. `where`: the option or recipe key that named them."""
    from ..errors import BevbuildError
    from ..taxonomy import Taxonomy

    try:
        tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    except BevbuildError:
        if typos_only:
            return
        raise
    for q in queries:
        if not tax.is_term(q):
            near = nearest_term(tax, q)
            if near is None and typos_only:
                continue
            raise BevbuildError(
                f"query {q!r} is not a term of taxonomy {tax.name!r}"
                + (f" (did you mean {near!r}?)" if near else "")
                + ", so no cell has a membership label for it (see `bevbuild taxonomy show`)",
                where,
            )
