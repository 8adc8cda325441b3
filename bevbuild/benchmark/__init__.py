"""`bevbuild benchmark`: protocol `bevbuild-benchmark/3` (docs/metrics.md) for any predictor.

- `stage`: the stage itself, each evaluation split scored beside the baselines.
- `inputs`: the thresholds, query embeddings and evaluation splits, checked; a split's
  samples as scored (x, x*, pooled x, content hash).
- `predictors`: the predictor protocol, how a spec names one (module:attr, entry points) and
  the predictor under test (a store, a spec, an object or the workspace's model).
- `scoring`: draws to per-sample counts at the dataset's resolution; the sampling time.
- `stores`: the `bevbuild-inputs/1` and `bevbuild-pred/1` stores for models outside Python.
- `report`: results.json, its tables (table.md, the terminal's) and the report folder;
  `figures`: the report's figures.
"""

from .report import PROTOCOL, markdown_table, rich_tables
from .stage import benchmark

__all__ = ["PROTOCOL", "benchmark", "markdown_table", "rich_tables"]
