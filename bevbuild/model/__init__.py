"""The reference HVAE (VDVAE with a posterior-matching encoder), its training and sampling.

Modules: `config` (ModelConfig, the shipped configs), `vdvae` (the network), `head` (the
output head's math), `loss`, `data` (the training data, BevDataset), `trainer` (`fit` with
its `TrainOptions`: the loop, its warm-ups, EMA, seeds, stopping and log) over `checkpoint`,
`ddp` and `device`; `train` (the stage), `predictor` (sampling) and `curves` (Figure 4).
docs/model.md.
"""

from __future__ import annotations

from .config import CONFIGS, ModelConfig, get_config
from .data import BevDataset
from .predictor import load_predictor

__all__ = ["CONFIGS", "BevDataset", "ModelConfig", "get_config", "load_predictor"]
