"""`bevbuild benchmark`: protocol `bevbuild-benchmark/2` (docs/metrics.md) for any predictor.

- `predictors`: the predictor protocol and how a spec names one (module:attr, entry points).
- `split`: an evaluation split as scored (x, x*, pooled x, sample set, content hash).
- `scoring`: draws to per-sample counts, at the dataset's resolution.
- `predictions`: the `bevbuild-inputs/1` and `bevbuild-pred/1` stores for models outside Python.
- `stage`: the stage itself and results.json; `report`: tables and figures.
"""

from .report import markdown_table, rich_tables
from .stage import PROTOCOL, benchmark

__all__ = ["PROTOCOL", "benchmark", "markdown_table", "rich_tables"]
