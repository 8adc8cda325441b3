"""The benchmark's metrics, defined once (docs/metrics.md), torchmetrics style: a small class
with `update` and `compute` per metric.

- IoU of one map and query over a mask M (paper eq. 34): |b ∩ b̂ ∩ M| / |(b ∪ b̂) ∩ M| with
  b = cos(x*, e_q) > τ_q (ground truth) and b̂ = cos(x̂*, e_q) > τ_q.
- Empty union (neither map has a member cell in M, a correct "absent"): the IoU is undefined
  and the sample is left out of that query's mean. For best-of-n, a sample is left out when
  any of its first n draws has an empty union (that draw is the best one).
- Best-of-n: the largest IoU among the first n draws of a sample; the mean over samples.
- mIoU (eq. 35): the mean over queries of their mean IoU; a query with no sample left in is
  left out of it.
- Mean cosine similarity (eq. 33): per map and draw the mean of cos(x̂*, x*) over M, then
  the mean over draws and samples; a map with an empty M is left out.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def best_of_n_values(samples: int) -> list[int]:
    """n = 1, 2, 4, …, up to and including `samples` (which ends the list if no power of 2)."""
    values, n = [], 1
    while n < samples:
        values.append(n)
        n *= 2
    return values + [samples]


def intersection_union(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell counts of intersection and union over the mask.

    pred (B, N, Q, H, W) bool (N draws), target (B, Q, H, W) bool, mask (B, H, W) bool;
    returns two (B, N, Q) int64 tensors.
    """
    m = mask[:, None, None]
    t = target[:, None]
    inter = (pred & t & m).sum(dim=(-2, -1))
    union = ((pred | t) & m).sum(dim=(-2, -1))
    return inter, union


class BestOfNIoU:
    """Per query the mean over samples of the best IoU among the first n draws."""

    def __init__(self, n_values: Sequence[int], num_queries: int):
        self.n_values = [int(n) for n in n_values]
        if not self.n_values or min(self.n_values) < 1:
            raise ValueError("n_values must be positive")
        self.num_queries = num_queries
        self.total = torch.zeros(num_queries, len(self.n_values), dtype=torch.float64)
        self.count = torch.zeros(num_queries, len(self.n_values), dtype=torch.int64)

    def update(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> None:
        """pred (B, N, Q, H, W), target (B, Q, H, W), mask (B, H, W), all bool."""
        self.update_counts(*intersection_union(pred.bool(), target.bool(), mask.bool()))

    def update_counts(self, inter: torch.Tensor, union: torch.Tensor) -> None:
        """(B, N, Q) intersection and union counts of each sample, draw and query."""
        if inter.shape[1] < max(self.n_values):
            raise ValueError(f"need {max(self.n_values)} draws per sample, got {inter.shape[1]}")
        iou = inter.double() / union.clamp(min=1).double()
        empty = union == 0
        for j, n in enumerate(self.n_values):
            best = iou[:, :n].masked_fill(empty[:, :n], -1.0).amax(dim=1)  # (B, Q)
            keep = ~empty[:, :n].any(dim=1)
            self.total[:, j] += torch.where(keep, best, 0.0).sum(dim=0)
            self.count[:, j] += keep.sum(dim=0)

    def compute(self) -> torch.Tensor:
        """(Q, len(n_values)) mean IoU in [0, 1]; NaN for a query with no sample left in."""
        out = self.total / self.count.clamp(min=1)
        return torch.where(self.count > 0, out, torch.nan)


def mean_iou(iou: torch.Tensor) -> torch.Tensor:
    """mIoU per column of a (Q, K) IoU table, over the queries that have a value."""
    return torch.nanmean(iou, dim=0)


class MeanCosine:
    """The mean over maps (samples × draws) of the masked mean cos(x̂*, x*) (eq. 33)."""

    def __init__(self):
        self.total = torch.zeros((), dtype=torch.float64)
        self.count = torch.zeros((), dtype=torch.int64)

    def update(self, cosine: torch.Tensor, mask: torch.Tensor) -> None:
        """cosine (B, N, H, W) per-cell cos(x̂*, x*) of N draws, mask (B, H, W) bool."""
        m = mask.bool()[:, None].expand_as(cosine)
        cells = m.sum(dim=(-2, -1))  # (B, N)
        per_map = torch.where(m, cosine.double(), 0.0).sum(dim=(-2, -1)) / cells.clamp(min=1)
        keep = cells > 0
        self.total += per_map[keep].sum()
        self.count += keep.sum()

    def compute(self) -> float:
        return float(self.total / self.count) if self.count > 0 else float("nan")
