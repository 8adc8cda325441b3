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
        self._last: tuple | None = None  # (key of x, what _prepare made of it)

    def _prepared(self, x: torch.Tensor, coords: bool) -> tuple:
        """x (in the basis' coordinates when `coords`), its `nearest` fill and observed
        cells: kept for the next call on the same x, as the benchmark draws one map's draws
        in several chunks."""
        # The key holds x itself: while it is kept, no other tensor can be this object.
        key = (x, x._version, coords)
        last = self._last
        if last is None or last[0][0] is not x or last[0][1:] != key[1:]:
            maps = x
            if coords:
                w = self.basis.to(x.device, torch.float32)
                maps = torch.einsum("dr,bdhw->brhw", w, x.float())
            filled = torch.stack([nearest(m) for m in maps])
            self._last = last = (key, (maps, filled, (maps != 0).any(dim=1)))
        return last[1]

    def _draws(self, x: torch.Tensor, n: int, coords: bool = False) -> torch.Tensor:
        """(B, D, H, W) -> (B, n, C, H, W) jittered fills, in x's channels (C = D) or the
        basis' coordinates (`coords`: C = r)."""
        x, filled, observed = self._prepared(x, coords)
        s = self.max_shift
        offsets = torch.randint(-s, s + 1, (x.shape[0], n, 2), generator=self.generator)
        out = []
        for m, fill, seen, off in zip(x, filled, observed, offsets, strict=True):
            shifted = [shift_replicated(fill, int(dy), int(dx)) for dy, dx in off.tolist()]
            out.append(torch.where(seen, m, torch.stack(shifted)))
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
            return self._draws(x, n, coords=True), w, torch.zeros(w.shape[0], device=x.device)

        return head


def embedding_basis(table: torch.Tensor) -> torch.Tensor:
    """(D, r) orthonormal columns spanning the rows of a (C, D) embedding table (QR)."""
    q, _ = torch.linalg.qr(table.double().t())
    return q.float()
