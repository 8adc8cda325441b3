"""The one counts -> embedding (bevbuild/cell_embedding.py), against the direct computation."""

from __future__ import annotations

import numpy as np
import torch

from bevbuild.cell_embedding import (
    counts_to_embedding,
    embedding_norm,
    gram,
    normalised_counts,
)
from bevbuild.taxonomy import Taxonomy


def _counts(shape, classes, seed=0):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 5, (*shape, classes)).astype(np.uint16)
    counts[0, 0] = 0  # an unobserved cell
    return counts


def test_every_form_is_the_normalised_mean_of_point_embeddings():
    table = Taxonomy.load("carla").embedding_table.astype(np.float32)
    counts = _counts((6, 5), len(table))
    direct = counts.astype(np.float64) @ table.astype(np.float64)
    norm = np.linalg.norm(direct, axis=-1, keepdims=True)
    expected = np.divide(direct, norm, out=np.zeros_like(direct), where=norm > 0)

    emb = counts_to_embedding(counts, table)
    assert emb.dtype == np.float32 and np.allclose(emb, expected, atol=1e-5)
    assert not emb[0, 0].any()
    tensor = counts_to_embedding(
        torch.from_numpy(counts.astype(np.float32)), torch.from_numpy(table)
    )
    assert np.allclose(tensor.numpy(), expected, atol=1e-5) and not tensor[0, 0].any()

    c = counts.astype(np.float32)
    assert np.allclose(embedding_norm(c, gram(table)), norm[..., 0], rtol=1e-5)
    flat = c.reshape(-1, c.shape[-1])
    assert np.allclose(embedding_norm(flat, gram(table)), norm.reshape(-1), rtol=1e-5)
    assert np.allclose(normalised_counts(c, gram(table)) @ table, expected, atol=1e-5)
