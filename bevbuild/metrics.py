"""The benchmark's metrics (protocol `bevbuild-benchmark/3`), defined once (docs/metrics.md),
torchmetrics style: the math as functions, and a small class with `update` and `compute` that
keeps only per-sample counts. Best-of-n IoU and the mean cosine, below; the set of draws
(`SampleSet`) in its own section.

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

import itertools
import math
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


# ---- protocol 3: the set of draws -------------------------------------------------------------
#
# d(A, B) = 1 − |A ∩ B| / |A ∪ B| of two membership maps inside a mask, 0 when both are empty.
# Per sample and query: error = mean_k d(Ŝ_k, Y), diversity = mean_{k<l} d(Ŝ_k, Ŝ_l) (every
# pair), GED = 2·error − diversity; the split's value is the mean over samples, then over the
# queries present on the mask. Calibration pools cells: p = the fraction of draws that are
# members, Brier = mean (p − y)², ECE over 10 equal-width bins binned as torchmetrics'
# BinaryCalibrationError (bucketize right, so p = 1 has a bin of its own; norm l1).

SET_MASKS = ("all", "unobs", "observed")
CALIBRATION_BINS = 10
RANGE_EDGES_M = (16.0, 32.0)  # bands 0–16 m, 16–32 m, beyond


def set_distance(inter: torch.Tensor, union: torch.Tensor) -> torch.Tensor:
    """d = 1 − inter / union elementwise (float64), 0 where the union is empty."""
    inter, union = inter.double(), union.double()
    return torch.where(union > 0, 1.0 - inter / union.clamp(min=1), 0.0)


def pair_counts(pred: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Intersections (Q, N, N) and member counts (Q, N) of every pair of N draws inside the
    mask: pred (N, Q, H, W) bool, mask (H, W) bool. One matrix product per query (0/1 floats,
    exact below 2^24 cells)."""
    n, q = pred.shape[:2]
    a = (pred & mask).reshape(n, q, -1).transpose(0, 1).float()  # (Q, N, cells)
    inter = torch.bmm(a, a.transpose(1, 2)).round().long()
    return inter, a.sum(dim=-1).round().long()


def pair_diversity(inter: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """(Q,) mean over the pairs k < l of d(Ŝ_k, Ŝ_l) from `pair_counts`; 0 with one draw."""
    q, n = sizes.shape
    if n < 2:
        return torch.zeros(q, dtype=torch.float64)
    first, second = torch.triu_indices(n, n, offset=1)
    union = sizes[:, first] + sizes[:, second] - inter[:, first, second]
    return set_distance(inter[:, first, second], union).mean(dim=-1)


def calibration_counts(
    p: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, bins: int = CALIBRATION_BINS
) -> tuple[torch.Tensor, torch.Tensor]:
    """Σ (p − y)² (Q,) and per bin [cells, Σ p, Σ y] (Q, 3, bins + 1) over the mask's cells:
    p (Q, H, W) float in [0, 1], target (Q, H, W) bool, mask (H, W) bool."""
    q = p.shape[0]
    # Bins are decided in p's own dtype, as torchmetrics does (edges of p's dtype).
    edges = torch.linspace(0, 1, bins + 1, dtype=p.dtype, device=p.device)
    index = (torch.bucketize(p[:, mask], edges, right=True) - 1).clamp(0, bins)
    pm = p[:, mask].double()  # (Q, cells)
    ym = target[:, mask].double()
    brier = ((pm - ym) ** 2).sum(dim=-1)
    flat = (index + torch.arange(q, device=pm.device)[:, None] * (bins + 1)).reshape(-1)
    size = q * (bins + 1)
    out = torch.stack(
        [
            torch.bincount(flat, minlength=size).double(),
            torch.bincount(flat, weights=pm.reshape(-1), minlength=size),
            torch.bincount(flat, weights=ym.reshape(-1), minlength=size),
        ]
    )  # (3, Q * (bins + 1))
    return brier.cpu(), out.reshape(3, q, bins + 1).transpose(0, 1).cpu()


def expected_calibration_error(bins: torch.Tensor) -> torch.Tensor:
    """ECE (l1) per row of (…, 3, B) [cells, Σ p, Σ y]: Σ_b |Σ y_b − Σ p_b| / cells; NaN
    without cells."""
    cells = bins[..., 0, :].sum(dim=-1)
    gap = (bins[..., 2, :] - bins[..., 1, :]).abs().sum(dim=-1)
    return torch.where(cells > 0, gap / cells.clamp(min=1), torch.nan)


def range_bands(grid: int, resolution_m: float, edges=RANGE_EDGES_M) -> torch.Tensor:
    """(len(edges) + 1, H, W) bool: the cells whose centre lies in each band of distance from
    the sensor (at the grid's centre corner, where the four middle cells meet)."""
    c = (torch.arange(grid, dtype=torch.float64) + 0.5 - grid / 2) * resolution_m
    r = torch.hypot(c[:, None], c[None, :])
    bounds = [0.0, *edges, math.inf]
    return torch.stack([(r >= lo) & (r < hi) for lo, hi in itertools.pairwise(bounds)])


def _pooled_per_draw(inter, union, present):
    """(Q, N) pooled IoU of each draw alone over the samples; NaN for absent queries."""
    i, u = inter.sum(dim=0).double().t(), union.sum(dim=0).double().t()
    iou = torch.where(u > 0, i / u.clamp(min=1), torch.nan)
    return torch.where(present[:, None], iou, torch.nan)


def spread_skill(diversity: float, error: float) -> float:
    """diversity ÷ error; 0 for a set with no error (its draws are all the truth)."""
    return diversity / error if error > 0 else 0.0 * diversity


def _mean_present(values: torch.Tensor, present: torch.Tensor) -> float:
    return float(values[present].mean()) if bool(present.any()) else math.nan


class SampleSet:
    """Protocol-3 accumulators of one method on one split: per sample the pair diversity of
    its draws on each of SET_MASKS, the calibration sums and the IoU counts per range band.
    The per-draw IoU counts against the truth are the method's `BestOfNIoU` (error, expected
    single draw and the selected draws come from it in `compute`)."""

    def __init__(self, num_queries: int, bands: torch.Tensor):
        self.num_queries = num_queries
        self.bands = bands.bool()  # (R, H, W)
        self._diversity: dict[str, list[torch.Tensor]] = {m: [] for m in SET_MASKS}
        q = num_queries
        self._brier = {m: torch.zeros(q, dtype=torch.float64) for m in MASKS}
        self._cells = {m: 0 for m in MASKS}
        self._bins = {
            m: torch.zeros(q, 3, CALIBRATION_BINS + 1, dtype=torch.float64) for m in MASKS
        }
        self._range: dict[str, list[tuple]] = {m: [] for m in MASKS}

    def update(self, pred: torch.Tensor, target: torch.Tensor, masks: dict) -> None:
        """One sample: pred (N, Q, H, W) bool draws, target (Q, H, W) bool, masks {"all",
        "unobs": (H, W) bool}."""
        unobs, observed = masks["unobs"], masks["all"] & ~masks["unobs"]
        iu, su = pair_counts(pred, unobs)
        io, so = pair_counts(pred, observed)  # All = Unobs. + observed: two products, not three
        for m, (inter, sizes) in {"all": (iu + io, su + so), "unobs": (iu, su),
                                  "observed": (io, so)}.items():  # fmt: skip
            self._diversity[m].append(pair_diversity(inter, sizes).cpu())
        members = pred.flatten(-2).float()  # (N, Q, cells)
        p = members.mean(dim=0).view(target.shape)
        # Range bands: counts within each mask x band as one product with their 0/1 columns.
        bands = self.bands.to(pred.device).flatten(-2)  # (R, cells)
        cols = torch.cat([masks[m].flatten()[None] & bands for m in MASKS]).float().t()
        both = (pred & target[None]).flatten(-2).float() @ cols  # (N, Q, 2R)
        drawn = members @ cols
        truth = target.flatten(-2).float() @ cols  # (Q, 2R)
        r = len(bands)
        for j, m in enumerate(MASKS):
            brier, bins = calibration_counts(p, target, masks[m])
            self._brier[m] += brier
            self._bins[m] += bins
            self._cells[m] += int(masks[m].sum())
            band = slice(j * r, (j + 1) * r)
            inter = both[..., band].round().long()
            union = drawn[..., band].round().long() + truth[None, :, band].round().long() - inter
            t = truth[:, band].round().long()
            # stored as (R, N, Q) and (R, Q), band first
            self._range[m].append(
                (inter.permute(2, 0, 1).cpu(), union.permute(2, 0, 1).cpu(), t.t().cpu())
            )

    def compute(self, iou: BestOfNIoU, queries: Sequence[str]) -> dict:
        """results.json's `sample_set` and `by_range` of the method (fractions; IoUs in
        percent), given its protocol-2 counts."""
        out: dict = {}
        truth_of = {}
        for m in MASKS:
            inter, union, truth = iou.counts(m)
            truth_of[m] = truth
            out[m] = self._mask_summary(m, inter, union, present_queries(truth), queries)
        observed_truth = truth_of["all"] - truth_of["unobs"]
        present = present_queries(observed_truth)
        div = self._stacked("observed")
        out["observed"] = {
            "diversity": _number(_mean_present(div, present)),
            "per_query": {
                q: {"diversity": _number(float(div[k]) if present[k] else math.nan)}
                for k, q in enumerate(queries)
            },
        }
        return {"sample_set": out, "by_range": self._by_range(iou, queries)}

    def _stacked(self, mask: str) -> torch.Tensor:
        rows = self._diversity[mask]
        if not rows:
            return torch.full((self.num_queries,), torch.nan, dtype=torch.float64)
        return torch.stack(rows).mean(dim=0)

    def _mask_summary(self, m, inter, union, present, queries) -> dict:
        q = self.num_queries
        if len(inter) == 0:
            nan = torch.full((q,), torch.nan, dtype=torch.float64)
            per_draw = torch.full((q, 1), torch.nan, dtype=torch.float64)
            error = nan
        else:
            per_draw = _pooled_per_draw(inter, union, present)  # (Q, N)
            error = set_distance(inter, union).mean(dim=1).mean(dim=0)  # (Q,)
        diversity = self._stacked(m)
        cells = self._cells[m]
        brier = self._brier[m] / cells if cells else torch.full((q,), torch.nan)
        ece = expected_calibration_error(self._bins[m])
        miou_k = torch.nanmean(per_draw, dim=0) if bool(present.any()) else per_draw[0]

        def entry(err, div, bri, ec, exp_mean, exp_std):
            return {
                "expected_miou": _percent(exp_mean),
                "expected_miou_std": _percent(exp_std),
                "diversity": _number(div),
                "error": _number(err),
                "ged": _number(2 * err - div),
                "spread_skill": _number(spread_skill(div, err)),
                "brier": _number(bri),
                "ece": _number(ec),
            }

        summary = entry(
            _mean_present(error, present),
            _mean_present(diversity, present),
            _mean_present(brier, present),
            _mean_present(ece, present),
            float(miou_k.mean()),
            float(miou_k.std(correction=0)) if len(miou_k) else math.nan,
        )
        summary["per_query"] = {}
        for k, name in enumerate(queries):
            if not present[k]:
                summary["per_query"][name] = entry(*[math.nan] * 6)
                continue
            row = per_draw[k]
            summary["per_query"][name] = entry(
                float(error[k]), float(diversity[k]), float(brier[k]), float(ece[k]),
                float(row.mean()), float(row.std(correction=0)),
            )  # fmt: skip
        bins = self._bins[m][present].sum(dim=0) if bool(present.any()) else self._bins[m][0] * 0
        count = bins[0]
        summary["reliability"] = {
            "cells": [int(c) for c in count.tolist()],
            "confidence": [_number(v) for v in (bins[1] / count.clamp(min=1)).tolist()],
            "frequency": [_number(v) for v in (bins[2] / count.clamp(min=1)).tolist()],
        }
        return summary

    def _by_range(self, iou: BestOfNIoU, queries: Sequence[str]) -> dict:
        selected = iou.selected()  # (S, len(n_values)): n = 1 first, n = N last
        edges = [0.0, *RANGE_EDGES_M]
        bands = [[lo, hi] for lo, hi in zip(edges, [*edges[1:], None], strict=True)]
        out: dict = {"bands_m": bands, "n": [iou.n_values[0], iou.n_values[-1]]}
        for m in MASKS:
            rows = self._range[m]
            per_band = []
            for r in range(len(self.bands)):
                if not rows:
                    per_band.append(
                        {"miou": [None, None], "iou": {q: [None, None] for q in queries}}
                    )
                    continue
                inter = torch.stack([row[0][r] for row in rows])  # (S, N, Q)
                union = torch.stack([row[1][r] for row in rows])
                truth = torch.stack([row[2][r] for row in rows])  # (S, Q)
                present = present_queries(truth)
                cols = []
                for j in (0, -1):
                    pooled = pooled_iou(inter, union, selected[:, j])
                    cols.append(torch.where(present, pooled, torch.nan))
                table = torch.stack(cols, dim=1)  # (Q, 2)
                per_band.append(
                    {
                        "miou": _percent(mean_iou(table)),
                        "iou": {q: _percent(table[k]) for k, q in enumerate(queries)},
                    }
                )
            out[m] = per_band
        return out


def _percent(v):
    if isinstance(v, torch.Tensor):
        return [_percent(float(x)) for x in v.tolist()]
    return None if v is None or math.isnan(v) else round(100.0 * v, 4)


def _number(v) -> float | None:
    return None if v is None or math.isnan(v) else round(float(v), 6)
