"""What fit-thresholds keeps of a split's observed cells, streamed sample by sample: per query
the similarity histograms and counts of members and non-members, and a uniform sample of
each class's similarities (the fit's input)."""

from __future__ import annotations

import numpy as np

from ..cell_embedding import embedding_norm, gram
from .histograms import HIST_BINS, histogram_bins
from .reservoir import Reservoir


def cell_statistics(
    counts: np.ndarray, table: np.ndarray, queries: np.ndarray, members: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per observed cell of a (..., C) count map: cos(cell embedding, e_q) and the share of
    its points in member classes, both (n_observed, Q), and the flat indices of the cells.

    The cell embedding is normalise(counts @ E); its norm comes from the C×C Gram matrix of
    E, so the D-dimensional embedding is never formed (C ≪ D).
    """
    c = counts.reshape(-1, counts.shape[-1])
    total = c.sum(axis=1, dtype=np.int64)
    cells = np.flatnonzero(total > 0)
    c = c[cells].astype(np.float32)
    norm = embedding_norm(c, gram(table), floor=1e-12)
    sim = (c @ (table @ queries.T)) / norm[:, None]
    share = (c @ members.astype(np.float32)) / total[cells, None]
    return np.clip(sim, -1.0, 1.0), share, cells


class SplitStatistics:
    """Per query: `hist` (Q, 2, HIST_BINS) [query, member?, bin], `totals` (Q, 2) cells
    [non-members, members], and the reservoirs `pos` / `neg` of member and non-member
    similarities (at most `max_per_class` each)."""

    def __init__(self, num_queries: int, max_per_class: int):
        self.pos = [Reservoir(max_per_class) for _ in range(num_queries)]
        self.neg = [Reservoir(max_per_class) for _ in range(num_queries)]
        self.hist = np.zeros((num_queries, 2, HIST_BINS), np.int64)
        self.totals = np.zeros((num_queries, 2), np.int64)

    def add(self, sim: np.ndarray, member: np.ndarray, keys: np.ndarray) -> None:
        """One sample's observed cells: similarities and membership (n, Q), and the uniform
        reservoir key of each cell (n,)."""
        bins = histogram_bins(sim)
        for k in range(len(self.pos)):
            m = member[:, k]
            self.hist[k, 1] += np.bincount(bins[m, k], minlength=HIST_BINS)
            self.hist[k, 0] += np.bincount(bins[~m, k], minlength=HIST_BINS)
            self.totals[k] += (int((~m).sum()), int(m.sum()))
            self.pos[k].add(keys[m], sim[m, k])
            self.neg[k].add(keys[~m], sim[~m, k])


def collect_statistics(inputs, member_fraction: float, max_per_class: int, rng, bar, split: str):
    """SplitStatistics of every sample of `inputs.store` (x*), a cell a member of a query when
    at least `member_fraction` of its points are in member classes; one reservoir key per
    observed cell from `rng`, sample by sample."""
    stats = SplitStatistics(len(inputs.queries), max_per_class)
    task = bar.add_task(f"thresholds on {split}", total=len(inputs.store))
    for i in range(len(inputs.store)):
        _, future = inputs.store.counts(i)
        sim, share, _ = cell_statistics(
            future, inputs.table, inputs.query_embeddings, inputs.members
        )
        keys = rng.random(len(sim))
        stats.add(sim, share >= member_fraction, keys)
        bar.advance(task)
    return stats
