"""The reference HVAE (VDVAE with a posterior-matching encoder), its training and sampling."""

from __future__ import annotations

from .config import CONFIGS, ModelConfig, get_config

__all__ = ["CONFIGS", "ModelConfig", "get_config", "load_predictor"]


def load_predictor(model_dir, device: str = "auto"):
    """The trained model in `model_dir` for sampling (EMA weights); see `Predictor`."""
    from .predictor import load_predictor as _load

    return _load(model_dir, device)
