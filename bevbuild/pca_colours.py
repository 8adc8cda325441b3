"""Cell embeddings shown as RGB: their first three principal components, stretched to [0, 1].

Two uses, two fits, one home:

- `pca_basis` / `PcaBasis` (torch, the benchmark's report): one basis for every image of a
  report, fit on the class embedding table (or the example cells of a dense dataset), each
  component stretched between its minimum and maximum.
- `pca_fit` / `CellBasis` and `pca_rgb` (numpy, `bevbuild show`): a basis fit jointly on
  the observed cells of two maps (x and x*, so their colours compare), each component
  stretched to its 1st-99th percentile.

Unobserved cells are `plotting.UNOBSERVED` in both. Either basis colours any embedding, so a
figure can key its PCA colours by the classes' h* (`class_key`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .plotting import UNOBSERVED

if TYPE_CHECKING:  # torch is imported where a basis is made: `show` needs only numpy
    import torch


@dataclass
class PcaBasis:
    """A fixed projection of embeddings onto RGB, shared by every image of a report."""

    mean: torch.Tensor  # (D,)
    components: torch.Tensor  # (3, D)
    lo: torch.Tensor  # (3,)
    hi: torch.Tensor  # (3,)
    table: torch.Tensor | None = None  # (C, D): the class embeddings it was fit on, if any

    def rgb(self, dense: torch.Tensor) -> np.ndarray:
        """(D, H, W) -> (H, W, 3) in [0, 1]; unobserved (zero) cells white."""
        import torch

        d = dense.float()
        proj = torch.einsum("dhw,kd->hwk", d - self.mean[:, None, None], self.components)
        rgb = ((proj - self.lo) / (self.hi - self.lo).clamp(min=1e-6)).clamp(0, 1)
        rgb[~(d != 0).any(dim=0)] = torch.tensor(UNOBSERVED)
        return rgb.numpy()

    def rgb_of(self, cells: np.ndarray) -> np.ndarray:
        """(..., D) embeddings -> (..., 3): their colours in this basis (every row observed)."""
        import torch

        flat = torch.as_tensor(np.asarray(cells, np.float32)).reshape(-1, cells.shape[-1])
        proj = (flat - self.mean) @ self.components.T
        rgb = ((proj - self.lo) / (self.hi - self.lo).clamp(min=1e-6)).clamp(0, 1)
        return rgb.numpy().reshape(*cells.shape[:-1], 3)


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
    fitted_on = points if table is not None and table.shape[0] >= 3 else None
    return PcaBasis(mean, comps, proj.min(dim=0).values, proj.max(dim=0).values, fitted_on)


@dataclass
class CellBasis:
    """numpy: the first principal components of a set of cells and their 1st-99th
    percentile range, the projection of `pca_rgb`."""

    mean: np.ndarray  # (D,)
    basis: np.ndarray  # (D, k), k <= 3
    lo: np.ndarray  # (k,)
    scale: np.ndarray  # (k,)

    def rgb_of(self, cells: np.ndarray) -> np.ndarray:
        """(..., D) embeddings -> (..., 3) in [0, 1] (missing components stay 0)."""
        proj = ((np.asarray(cells, np.float64) - self.mean) @ self.basis - self.lo) / self.scale
        out = np.zeros((*proj.shape[:-1], 3))
        out[..., : proj.shape[-1]] = np.clip(proj, 0, 1)
        return out


def pca_fit(maps) -> CellBasis | None:
    """The basis of the observed cells of `maps` (each (H, W, D)) together; None when fewer
    than two cells are observed."""
    cells = np.concatenate([m[np.linalg.norm(m, axis=-1) > 0] for m in maps])
    if len(cells) < 2:
        return None
    mean = cells.mean(0)
    _, _, vt = np.linalg.svd(cells - mean, full_matrices=False)
    basis = vt[:3].T
    proj = (cells - mean) @ basis
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    return CellBasis(mean, basis, lo, np.where(hi > lo, hi - lo, 1.0))


def pca_rgb(present, future, basis: CellBasis | None = None):
    """(H, W, 3) float images of both maps: the first three principal components of their
    observed cell embeddings (fit jointly, so colours compare, unless `basis` is given), each
    stretched to its 1st-99th percentile; unobserved cells `UNOBSERVED`."""
    maps = [present, future]
    basis = basis or pca_fit(maps)
    out = []
    for m in maps:
        img = np.empty((*m.shape[:2], 3))
        img[:] = UNOBSERVED
        seen = np.linalg.norm(m, axis=-1) > 0
        if basis is not None:
            img[seen] = basis.rgb_of(m[seen])
        out.append(img)
    return out


def class_key(basis, table: np.ndarray, names: list[str], shown: np.ndarray):
    """(colours, names) of the classes `shown` (a boolean per row of `table`), each the
    colour of its h* in `basis` (a PcaBasis or a CellBasis): the key of a PCA panel."""
    rows = np.flatnonzero(shown)
    colors = basis.rgb_of(np.asarray(table, np.float32)[rows]) if len(rows) else np.zeros((0, 3))
    return [tuple(c) for c in colors], [names[r] for r in rows]
