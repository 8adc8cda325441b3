"""`bevbuild fit-thresholds`: sufficient-similarity thresholds by one-feature logistic
regression (paper eq. 36; docs/metrics.md).

- `inputs`: the split's class-count dataset and the taxonomy's view of the queries, checked.
- `statistics`: per observed cell of x*, its similarity to each query and membership,
  streamed into histograms, counts and uniform samples (`reservoir`).
- `fit`: the logistic fit, τ = −b/w.
- `histograms`: the similarity histograms and their PNGs; `result`: thresholds.json.
- `stage`: the stage itself. thresholds.json is read back by `bevbuild.thresholds_file`.
"""

from .fit import ThresholdFit, fit_logistic_threshold, fit_queries, sample_balanced
from .histograms import HIST_BINS, histogram_bins, query_slug, write_histograms
from .inputs import ThresholdInputs, read_inputs
from .reservoir import Reservoir
from .result import thresholds_result
from .stage import HASHED_SECTIONS, fit_thresholds
from .statistics import SplitStatistics, cell_statistics, collect_statistics

__all__ = [
    "HASHED_SECTIONS",
    "HIST_BINS",
    "Reservoir",
    "SplitStatistics",
    "ThresholdFit",
    "ThresholdInputs",
    "cell_statistics",
    "collect_statistics",
    "fit_logistic_threshold",
    "fit_queries",
    "fit_thresholds",
    "histogram_bins",
    "query_slug",
    "read_inputs",
    "sample_balanced",
    "thresholds_result",
    "write_histograms",
]
