"""`bevbuild benchmark`: protocol `bevbuild-benchmark/3` (docs/metrics.md) for any predictor.

- `predictors`: the predictor protocol and how a spec names one (module:attr, entry points).
- `inputs`: the thresholds, query embeddings and evaluation datasets, checked.
- `scored`: the predictor under test (a store, a spec or the workspace's model) as a Method.
- `split`: an evaluation split as scored (x, x*, pooled x, sample set, content hash).
- `scoring`: draws to per-sample counts, at the dataset's resolution.
- `evaluation`: one split scored, the baselines beside; `latency`: sampling time.
- `predictions`: the `bevbuild-inputs/1` and `bevbuild-pred/1` stores for models outside Python.
- `results`: results.json; `tables` (torch-free) and `figures`; `report`: the report folder.
- `stage`: the stage itself.
"""

from .results import PROTOCOL
from .stage import benchmark
from .tables import markdown_table, rich_tables

__all__ = ["PROTOCOL", "benchmark", "markdown_table", "rich_tables"]
