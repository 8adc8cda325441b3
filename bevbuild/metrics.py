"""The benchmark's metrics under protocol `bevbuild-benchmark/2`, defined once (docs/metrics.md),
torchmetrics style: the math as functions, and a small class with `update` and `compute` that
keeps only per-sample counts.

- Membership maps: b = cos(·, e_q) > τ_q for x* (ground truth) and for each draw x̂*.
- Per sample, draw and query, over a mask M: intersection |b ∩ b̂ ∩ M| and union
  |(b ∪ b̂) ∩ M| (`intersection_union`).
- Present queries (`present_queries`): a query with no ground-truth member cell in any sample
  of the split within M is absent; it is left out of mIoU for every method and n.
- One draw per sample (`select_draws`): for best-of-n, the draw among the first n with the
  highest mean IoU over the queries present on the All mask, a query with an empty union in
  that sample counting 1; ties to the lower index. The same draw is used for every query and
  both masks.
- Pooled IoU (`pooled_iou`): Σ intersection / Σ union over the split's samples, of the
  selected draws; mIoU (`mean_iou`) = the mean over present queries.
- Mean cosine similarity (eq. 33): per map and draw the mean of cos(x̂*, x*) over M, then the
  mean over draws and samples; a map with an empty M is left out.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

MASKS = ("all", "unobs")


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


def truth_counts(target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, Q) ground-truth member cells within the mask: target (B, Q, H, W), mask (B, H, W)."""
    return (target & mask[:, None]).sum(dim=(-2, -1))


def present_queries(truth: torch.Tensor) -> torch.Tensor:
    """(Q,) bool: queries with a ground-truth member cell in some sample; truth (S, Q)."""
    return (truth > 0).any(dim=0)


def sample_scores(inter: torch.Tensor, union: torch.Tensor, scored: torch.Tensor) -> torch.Tensor:
    """(S, N) mean IoU over the `scored` (Q,) queries of each sample and draw; a query whose
    union is empty in the sample counts 1 (a correct absent). All-False `scored`: zeros."""
    iou = torch.where(union > 0, inter.double() / union.clamp(min=1).double(), 1.0)
    if not bool(scored.any()):
        return torch.zeros(iou.shape[:2], dtype=torch.float64)
    return iou[..., scored].mean(dim=-1)


def select_draws(scores: torch.Tensor, n: int) -> torch.Tensor:
    """(S,) index of the best of the first n draws per sample; ties to the lower index
    (torch.argmax returns the first maximum)."""
    return scores[:, :n].argmax(dim=1)


def pooled_iou(inter: torch.Tensor, union: torch.Tensor, selected: torch.Tensor) -> torch.Tensor:
    """(Q,) Σ intersection / Σ union over samples of their selected draw; NaN where the
    pooled union is 0. inter, union (S, N, Q), selected (S,)."""
    rows = torch.arange(len(selected))
    i = inter[rows, selected].sum(dim=0).double()
    u = union[rows, selected].sum(dim=0).double()
    return torch.where(u > 0, i / u.clamp(min=1), torch.nan)


def mean_iou(iou: torch.Tensor) -> torch.Tensor:
    """mIoU per column of a (Q, K) IoU table over the queries that have a value (NaN: absent)."""
    return torch.nanmean(iou, dim=0)


class BestOfNIoU:
    """Protocol-2 best-of-n pooled IoU of one method on one split, for both masks.

    `update` takes a batch of samples with their draws; only (S, N, Q) counts are kept, so
    the selection, which needs the split's present queries, happens in `compute`.
    """

    def __init__(self, n_values: Sequence[int], num_queries: int):
        self.n_values = [int(n) for n in n_values]
        if not self.n_values or min(self.n_values) < 1:
            raise ValueError("n_values must be positive")
        self.num_queries = num_queries
        self._inter: dict[str, list[torch.Tensor]] = {m: [] for m in MASKS}
        self._union: dict[str, list[torch.Tensor]] = {m: [] for m in MASKS}
        self._truth: dict[str, list[torch.Tensor]] = {m: [] for m in MASKS}

    def update(self, pred: torch.Tensor, target: torch.Tensor, masks: dict) -> None:
        """pred (B, N, Q, H, W), target (B, Q, H, W), masks {"all"|"unobs": (B, H, W)}, bool."""
        for m in MASKS:
            mask = masks[m].bool()
            inter, union = intersection_union(pred.bool(), target.bool(), mask)
            self.update_counts(m, inter, union, truth_counts(target.bool(), mask))

    def update_counts(
        self, mask: str, inter: torch.Tensor, union: torch.Tensor, truth: torch.Tensor
    ) -> None:
        """(B, N, Q) intersection and union counts and (B, Q) ground-truth counts of a mask."""
        if inter.shape[1] < max(self.n_values) and inter.shape[1] != 1:
            raise ValueError(f"need {max(self.n_values)} draws per sample, got {inter.shape[1]}")
        self._inter[mask].append(inter.cpu().long())
        self._union[mask].append(union.cpu().long())
        self._truth[mask].append(truth.cpu().long())

    def counts(self, mask: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(S, N, Q) intersection, union and (S, Q) truth counts of every sample so far."""
        if not self._inter[mask]:
            empty = torch.zeros(0, 1, self.num_queries, dtype=torch.int64)
            return empty, empty.clone(), torch.zeros(0, self.num_queries, dtype=torch.int64)
        return (
            torch.cat(self._inter[mask]),
            torch.cat(self._union[mask]),
            torch.cat(self._truth[mask]),
        )

    def selected(self) -> torch.Tensor:
        """(S, len(n_values)) the draw selected for each sample and n (one draw: all 0)."""
        inter, union, truth = self.counts("all")
        scores = sample_scores(inter, union, present_queries(truth))
        cols = [select_draws(scores, min(n, scores.shape[1])) for n in self.n_values]
        return torch.stack(cols, dim=1) if len(scores) else torch.zeros(0, len(cols)).long()

    def compute(self) -> dict[str, torch.Tensor]:
        """{mask: (Q, len(n_values)) pooled IoU in [0, 1]}; NaN for a query absent on the mask
        (no ground-truth member in any sample)."""
        selected = self.selected()
        out = {}
        for m in MASKS:
            inter, union, truth = self.counts(m)
            table = torch.full(
                (self.num_queries, len(self.n_values)), torch.nan, dtype=torch.float64
            )
            if len(inter):
                present = present_queries(truth)
                for j in range(len(self.n_values)):
                    table[:, j] = torch.where(
                        present, pooled_iou(inter, union, selected[:, j]), torch.nan
                    )
            out[m] = table
        return out


class MeanCosine:
    """The mean over maps (samples × draws) of the masked mean cos(x̂*, x*) (eq. 33)."""

    def __init__(self):
        self.total = torch.zeros((), dtype=torch.float64)
        self.count = torch.zeros((), dtype=torch.int64)

    def update(self, cosine_sum: torch.Tensor, cells: torch.Tensor) -> None:
        """cosine_sum (B, N) Σ over the mask of cos(x̂*, x*) per draw; cells (B,) |mask|."""
        cells = cells.to(cosine_sum.device)
        per_map = cosine_sum.double() / cells.clamp(min=1)[:, None].double()
        keep = (cells > 0)[:, None].expand_as(per_map)
        self.total += per_map[keep].sum().cpu()
        self.count += keep.sum().cpu()

    def compute(self) -> float:
        return float(self.total / self.count) if self.count > 0 else float("nan")
