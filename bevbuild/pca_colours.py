"""Cell embeddings shown as RGB: their first three principal components, stretched to [0, 1].

Two uses, two fits, one home:

- `pca_basis` / `PcaBasis` (torch, the benchmark's report): one basis for every image of a
  report, fit on the class embedding table (or the example cells of a dense dataset), each
  component stretched between its minimum and maximum; unobserved cells white.
- `pca_rgb` (numpy, `bevbuild show`): a basis fit jointly on the observed cells of two maps
  (x and x*, so their colours compare), each component stretched to its 1st-99th
  percentile; unobserved cells black.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported where a basis is made: `show` needs only numpy
    import torch


@dataclass
class PcaBasis:
    """A fixed projection of embeddings onto RGB, shared by every image of a report."""

    mean: torch.Tensor  # (D,)
    components: torch.Tensor  # (3, D)
    lo: torch.Tensor  # (3,)
    hi: torch.Tensor  # (3,)

    def rgb(self, dense: torch.Tensor) -> np.ndarray:
        """(D, H, W) -> (H, W, 3) in [0, 1]; unobserved (zero) cells white."""
        import torch

        d = dense.float()
        proj = torch.einsum("dhw,kd->hwk", d - self.mean[:, None, None], self.components)
        rgb = ((proj - self.lo) / (self.hi - self.lo).clamp(min=1e-6)).clamp(0, 1)
        rgb[~(d != 0).any(dim=0)] = 1.0
        return rgb.numpy()


def pca_basis(table: torch.Tensor | None, figures: dict | None = None) -> PcaBasis:
    """PCA of the class embedding table (or, for dense datasets, of the example cells)."""
    import torch

    if table is not None and table.shape[0] >= 3:
        points = table.float()
    else:
        cells = [ex["future"].flatten(1).T for exs in (figures or {}).values() for ex in exs]
        points = torch.cat(cells) if cells else torch.eye(3)
        points = points[(points != 0).any(dim=1)][:20000]
    mean = points.mean(dim=0)
    _, _, v = torch.linalg.svd(points - mean, full_matrices=False)
    comps = v[:3]
    proj = (points - mean) @ comps.T
    return PcaBasis(mean, comps, proj.min(dim=0).values, proj.max(dim=0).values)


def pca_rgb(present, future):
    """(H, W, 3) float images of both maps: the first three principal components of their
    observed cell embeddings (fit jointly, so colours compare), each stretched to its 1st-99th
    percentile; unobserved cells black."""
    maps = [present, future]
    seen = [np.linalg.norm(m, axis=-1) > 0 for m in maps]
    cells = np.concatenate([m[s] for m, s in zip(maps, seen, strict=True)])
    out = [np.zeros((*m.shape[:2], 3)) for m in maps]
    if len(cells) < 2:
        return out
    mean = cells.mean(0)
    _, _, vt = np.linalg.svd(cells - mean, full_matrices=False)
    basis = vt[:3].T
    proj = (cells - mean) @ basis
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    scale = np.where(hi > lo, hi - lo, 1.0)
    for img, m, s in zip(out, maps, seen, strict=True):
        rgb = ((m[s] - mean) @ basis - lo) / scale
        img[s, : rgb.shape[1]] = np.clip(rgb, 0, 1)
    return out
