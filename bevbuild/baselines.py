"""Baselines the benchmark scores beside the model (docs/metrics.md, "Baselines").

Both take a channel-first map (C, H, W) (embeddings or class counts: anything whose zero
vector means unobserved) and return a map of the same shape and type, one "draw" each.
"""

from __future__ import annotations

import numpy as np
import torch


def present(x):
    """x itself: the past→present accumulation. Unobserved cells stay zero vectors, so they
    are never members of any query."""
    return x


def nearest(x):
    """Each unobserved cell takes the vector of its nearest observed cell (Euclidean distance
    between cell centres; ties go to scipy's choice). A map with no observed cell is returned
    unchanged."""
    from scipy.ndimage import distance_transform_edt

    is_torch = isinstance(x, torch.Tensor)
    observed = (x != 0).any(dim=0) if is_torch else np.any(x != 0, axis=0)
    observed_np = observed.cpu().numpy() if is_torch else observed
    if not observed_np.any() or observed_np.all():
        return x.clone() if is_torch else x.copy()
    _, (ii, jj) = distance_transform_edt(~observed_np, return_indices=True)
    if is_torch:
        ii = torch.as_tensor(ii, device=x.device)
        jj = torch.as_tensor(jj, device=x.device)
    return x[:, ii, jj]


class Present:
    """The `present` baseline as a predictor (docs/benchmarking-your-model.md): one draw, x."""

    deterministic = True  # one draw is every draw: the benchmark asks for n = 1

    def sample(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """(B, D, H, W) -> (B, n, D, H, W), every draw x (a view, no copy)."""
        return present(x)[:, None].expand(-1, n, -1, -1, -1)


class Nearest:
    """The `nearest` baseline as a predictor: one draw, `nearest(x)` per map."""

    deterministic = True

    def sample(self, x: torch.Tensor, n: int) -> torch.Tensor:
        filled = torch.stack([nearest(m) for m in x])
        return filled[:, None].expand(-1, n, -1, -1, -1)
