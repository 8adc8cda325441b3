"""Baselines the benchmark scores beside the model (docs/metrics.md, "Baselines").

`present` and `nearest` take a channel-first map (C, H, W) (embeddings or class counts:
anything whose zero vector means unobserved) and return a map of the same shape and type, one
"draw" each. `Jitter` is the stochastic control: many draws that only hedge.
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


def shift_replicated(maps: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """(C, H, W) moved by (dy, dx) cells (out[i, j] = maps[i - dy, j - dx]), the edge rows and
    columns replicated into the cells the shift uncovers."""
    _, h, w = maps.shape
    rows = (torch.arange(h, device=maps.device) - dy).clamp(0, h - 1)
    cols = (torch.arange(w, device=maps.device) - dx).clamp(0, w - 1)
    return maps[:, rows][:, :, cols]


class Jitter:
    """The stochastic control `jitter`: `nearest`'s fill with the unobserved part of each draw
    shifted by a random offset in {-max_shift..max_shift}² cells (edges replicated), x kept
    where observed. It knows nothing `nearest` does not, so what it gains at best-of-N or in
    GED is what those reward in a sampler that only spreads its guesses.

    Offsets come from the predictor's own generator, seeded once (`seed`): the same seed gives
    the same draws in the same order. With `basis`, an orthonormal (D, r) basis of a space
    holding every cell of x (a counts dataset's embedding rows), `sample_head` gives the draws
    in its r coordinates, so scoring never forms the D-channel maps."""

    max_shift = 3

    def __init__(self, seed: int = 0, basis: torch.Tensor | None = None):
        self.generator = torch.Generator().manual_seed(int(seed))
        self.basis = basis

    def _draws(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """(B, C, H, W) -> (B, n, C, H, W) jittered fills, in whatever channels x has."""
        s = self.max_shift
        offsets = torch.randint(-s, s + 1, (x.shape[0], n, 2), generator=self.generator)
        out = []
        for m, off in zip(x, offsets, strict=True):
            filled = nearest(m)
            observed = (m != 0).any(dim=0)
            shifted = [shift_replicated(filled, int(dy), int(dx)) for dy, dx in off.tolist()]
            out.append(torch.where(observed, m, torch.stack(shifted)))
        return torch.stack(out)

    def sample(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """(B, D, H, W) -> (B, n, D, H, W)."""
        return self._draws(x, n)

    @property
    def sample_head(self):
        """The draws as (h, W, b) with x̂ = normalise(W h + b) when a basis is known, else None
        (the benchmark then scores `sample`'s maps)."""
        if self.basis is None:
            return None

        def head(x: torch.Tensor, n: int):
            w = self.basis.to(x.device, torch.float32)
            coords = torch.einsum("dr,bdhw->brhw", w, x.float())
            return self._draws(coords, n), w, torch.zeros(w.shape[0], device=x.device)

        return head


def embedding_basis(table: torch.Tensor) -> torch.Tensor:
    """(D, r) orthonormal columns spanning the rows of a (C, D) embedding table (QR)."""
    q, _ = torch.linalg.qr(table.double().t())
    return q.float()
