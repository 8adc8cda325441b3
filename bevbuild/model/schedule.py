"""What changes with the step: the learning-rate warm-up and the KL warm-up."""

from __future__ import annotations

from .config import ModelConfig


def lr_at(cfg: ModelConfig, step: int) -> float:
    """Linear warm-up over `warmup_iters` steps, then constant (VDVAE)."""
    return cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_iters))


def kl_weight_at(cfg: ModelConfig, step: int) -> float:
    """The KL terms' weight: rising linearly to 1 over `kl_warmup_iters` steps (0: always 1)."""
    if cfg.kl_warmup_iters <= 0:
        return 1.0
    return min(1.0, (step + 1) / cfg.kl_warmup_iters)
