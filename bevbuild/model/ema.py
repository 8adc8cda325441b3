"""The exponential moving average of the weights, the weights a trained model samples with."""

from __future__ import annotations

import torch


class EMA:
    """Exponential moving average of a model's parameters (buffers copied), in place."""

    def __init__(self, ema: torch.nn.Module, model: torch.nn.Module, rate: float):
        self.rate = rate
        self.targets = list(ema.parameters())
        self.sources = list(model.parameters())
        self.buffers = list(zip(ema.buffers(), model.buffers(), strict=True))

    @torch.no_grad()
    def update(self) -> None:
        # One fused call over all tensors: the per-tensor Python loop cost 10% of a step.
        torch._foreach_lerp_(self.targets, self.sources, 1.0 - self.rate)
        for target, source in self.buffers:
            target.copy_(source)
