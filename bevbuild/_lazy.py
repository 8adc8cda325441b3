"""The names the top package exports (docs/api.md), each imported from its module on first use,
so that `import bevbuild` loads no torch, zarr or numpy (PEP 562's module `__getattr__`)."""

from __future__ import annotations

import importlib
import sys

PUBLIC = {
    "open_dataset": "records",
    "DatasetReader": "records",
    "Sample": "records",
    "TorchDataset": "torch_dataset",
    "evaluate": "api",
    "Results": "api",
    "BestOfNMIoU": "api",
    "BevbuildError": "errors",
}


def __getattr__(name: str):
    module = PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'bevbuild' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"bevbuild.{module}"), name)
    setattr(sys.modules["bevbuild"], name, value)  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*vars(sys.modules["bevbuild"]), *PUBLIC})
