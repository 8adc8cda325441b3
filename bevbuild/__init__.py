"""bevbuild: open-vocabulary BEV world-model datasets from LiDAR logs.

The Python API (docs/api.md), each name imported on first use (`_lazy`), so that
`import bevbuild` stays light:

- `open_dataset(path)` -> `DatasetReader`: a dataset's metadata and `Sample` records;
- `TorchDataset(path, ...)`: the records as tensors, a `torch.utils.data.Dataset`;
- `evaluate(predictor, workspace, ...)` -> `Results`: the benchmark of a predictor object;
- `BestOfNMIoU`: the benchmark's metric with `update` and `compute`;
- `BevbuildError`: every error about bad input (one line, naming the file).
"""

from ._lazy import __dir__ as __dir__
from ._lazy import __getattr__ as __getattr__

__version__ = "0.1.0"

__all__ = [
    "BestOfNMIoU",
    "BevbuildError",
    "DatasetReader",
    "Results",
    "Sample",
    "TorchDataset",
    "__version__",
    "evaluate",
    "open_dataset",
]
