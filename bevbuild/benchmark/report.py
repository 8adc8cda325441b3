"""The benchmark's report folder: results.json (strict JSON), table.md, the figures and the
resolved recipe, written atomically."""

from __future__ import annotations

import json

from ..pca_colours import pca_basis
from .figures import write_curves, write_qualitative, write_reliability, write_unconditional
from .tables import markdown_table


def write_report(directory, recipe, results, inputs, figures, table, unconditional=None):
    """results.json, table.md, the figures and the resolved recipe, written atomically."""
    from ..atomic import atomic_dir, write_text

    with atomic_dir(directory) as tmp:
        # Strict JSON: an undefined value is null, never NaN (a ValueError here is a bug).
        write_text(tmp / "results.json", json.dumps(results, indent=2, allow_nan=False) + "\n")
        write_text(tmp / "table.md", markdown_table(results))
        recipe.write_resolved(tmp)
        basis = pca_basis(table, figures)
        for split, res in results["splits"].items():
            write_curves(tmp / f"curves-{split}.png", split, res, results)
            write_reliability(tmp / f"reliability-{split}.png", split, res, results)
            if figures.get(split):
                write_qualitative(
                    tmp / f"samples-{split}.png", split, figures[split], basis, inputs, results
                )
        if unconditional is not None:
            write_unconditional(tmp / "unconditional.png", unconditional, basis, inputs)
