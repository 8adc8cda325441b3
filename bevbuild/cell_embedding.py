"""A cell's embedding from its class counts: normalise(counts @ E) (docs/formats.md).

E is the (C, D) class-embedding table of a dataset (the taxonomy's h*). A cell with no point
has the zero vector (unobserved). Where C ≪ D the norm |counts @ E| is computed from the
C × C Gram matrix E Eᵀ, so the D-dimensional map is never formed. numpy arrays and torch
tensors are both accepted, each computed with its own library's arithmetic.
"""

from __future__ import annotations

import numpy as np


def l2_normalise(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """v / |v| along `axis`; zero where |v| = 0."""
    norm = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def counts_to_embedding(counts, table):
    """(..., C) counts -> (..., D) normalise(counts @ E); zero where nothing was observed.

    numpy: float32; torch: in the counts' dtype and device (`torch.nn.functional.normalize`)."""
    if isinstance(counts, np.ndarray):
        return l2_normalise(counts.astype(np.float32) @ np.asarray(table).astype(np.float32))
    import torch

    return torch.nn.functional.normalize(counts @ table.to(counts.device), dim=-1)


def gram(table: np.ndarray) -> np.ndarray:
    """E Eᵀ, (C, C): what |counts @ E| needs of the table."""
    return table @ table.T


def embedding_norm(counts: np.ndarray, gram_matrix: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """|counts @ E| of (N, C) or (H, W, C) float counts, from the Gram matrix E Eᵀ;
    `floor` bounds the squared norm from below (rounding can make it slightly negative)."""
    subscripts = "nc,nc->n" if counts.ndim == 2 else "hwc,hwc->hw"
    sq = np.einsum(subscripts, counts @ gram_matrix, counts)
    return np.sqrt(np.maximum(sq, floor))


def normalised_counts(counts: np.ndarray, gram_matrix: np.ndarray) -> np.ndarray:
    """(H, W, C) counts / |counts @ E|: the cell embedding in the basis of the classes (its
    embedding is this @ E); zero where nothing was observed."""
    norm = embedding_norm(counts, gram_matrix)[..., None]
    return np.divide(counts, norm, out=np.zeros_like(counts), where=norm > 0)
