"""Metrics against torchmetrics' binary Jaccard index, and the edge cases of docs/metrics.md."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchmetrics.classification import BinaryJaccardIndex

from bevbuild.metrics import BestOfNIoU, MeanCosine, best_of_n_values, mean_iou


def _random_case(seed, b=6, n=8, q=3, h=12, w=10):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(b, n, q, h, w, generator=g) < torch.rand(1, 1, q, 1, 1, generator=g)
    target = torch.rand(b, q, h, w, generator=g) < 0.4
    mask = torch.rand(b, h, w, generator=g) < 0.7
    return pred, target, mask


def _reference(pred, target, mask, n_values):
    """Per query and n: best-of-n mean with torchmetrics computing each draw's IoU."""
    b, n, q = pred.shape[:3]
    out = torch.full((q, len(n_values)), math.nan, dtype=torch.float64)
    for k in range(q):
        for j, nv in enumerate(n_values):
            scores = []
            for s in range(b):
                m = mask[s]
                t = target[s, k][m]
                draws = [pred[s, d, k][m] for d in range(nv)]
                if any(not (p | t).any() for p in draws):
                    continue  # an empty union: left out (docs/metrics.md)
                scores.append(max(BinaryJaccardIndex()(p.int(), t.int()).item() for p in draws))
            if scores:
                out[k, j] = sum(scores) / len(scores)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_best_of_n_iou_matches_torchmetrics_on_random_masks(seed):
    pred, target, mask = _random_case(seed)
    metric = BestOfNIoU([1, 2, 4, 8], num_queries=3)
    metric.update(pred[:4], target[:4], mask[:4])  # two updates: accumulation over batches
    metric.update(pred[4:], target[4:], mask[4:])
    ref = _reference(pred, target, mask, [1, 2, 4, 8])
    torch.testing.assert_close(metric.compute(), ref, rtol=0, atol=1e-6)


def test_single_draw_iou_is_torchmetrics_per_sample_mean():
    pred, target, mask = _random_case(7, n=1, q=1)
    metric = BestOfNIoU([1], 1)
    metric.update(pred, target, mask)
    per_sample = [
        BinaryJaccardIndex()(pred[s, 0, 0][mask[s]].int(), target[s, 0][mask[s]].int())
        for s in range(len(pred))
    ]
    assert metric.compute()[0, 0].item() == pytest.approx(torch.stack(per_sample).mean().item())


def test_empty_union_leaves_the_sample_out_of_that_querys_mean():
    h = w = 4
    target = torch.zeros(2, 2, h, w, dtype=torch.bool)
    pred = torch.zeros(2, 1, 2, h, w, dtype=torch.bool)
    mask = torch.ones(2, h, w, dtype=torch.bool)
    # Query 0: sample 0 has truth and a half-right prediction; sample 1 is empty in both.
    target[0, 0, :2] = True
    pred[0, 0, 0, :1] = True
    # Query 1: nothing anywhere.
    metric = BestOfNIoU([1], 2)
    metric.update(pred, target, mask)
    iou = metric.compute()
    assert iou[0, 0].item() == pytest.approx(0.5)  # not (0.5 + 1) / 2 nor (0.5 + 0) / 2
    assert metric.count[0, 0].item() == 1
    assert math.isnan(iou[1, 0].item())
    assert mean_iou(iou).item() == pytest.approx(0.5)  # the query without samples is left out


def test_false_positives_on_an_empty_truth_count_as_zero():
    target = torch.zeros(1, 1, 3, 3, dtype=torch.bool)
    pred = torch.zeros(1, 1, 1, 3, 3, dtype=torch.bool)
    pred[0, 0, 0, 1, 1] = True
    metric = BestOfNIoU([1], 1)
    metric.update(pred, target, torch.ones(1, 3, 3, dtype=torch.bool))
    assert metric.compute()[0, 0].item() == 0.0 and metric.count.item() == 1


def test_cells_outside_the_mask_do_not_count():
    target = torch.zeros(1, 1, 2, 2, dtype=torch.bool)
    pred = torch.zeros(1, 1, 1, 2, 2, dtype=torch.bool)
    target[0, 0, 0, 0] = pred[0, 0, 0, 0, 0] = True
    pred[0, 0, 0, 1, 1] = True  # a false positive, outside the mask
    mask = torch.tensor([[[True, True], [True, False]]])
    metric = BestOfNIoU([1], 1)
    metric.update(pred, target, mask)
    assert metric.compute()[0, 0].item() == 1.0
    # An empty mask is an empty union: left out.
    metric.update(pred, target, torch.zeros_like(mask))
    assert metric.count.item() == 1


def test_a_perfect_empty_draw_ends_the_samples_best_of_n():
    # Truth empty; draw 0 has a false positive (IoU 0), draw 1 correctly predicts nothing.
    target = torch.zeros(1, 1, 3, 3, dtype=torch.bool)
    pred = torch.zeros(1, 2, 1, 3, 3, dtype=torch.bool)
    pred[0, 0, 0, 0, 0] = True
    metric = BestOfNIoU([1, 2], 1)
    metric.update(pred, target, torch.ones(1, 3, 3, dtype=torch.bool))
    assert metric.count[0].tolist() == [1, 0]
    assert metric.compute()[0, 0].item() == 0.0 and math.isnan(metric.compute()[0, 1].item())


@settings(max_examples=40, deadline=None)
# Some compiled dependency sets flush-to-zero in this process; no subnormals wanted anyway.
@given(seed=st.integers(0, 10_000), density=st.floats(0.0, 1.0, allow_subnormal=False))
def test_best_of_n_never_decreases_with_n(seed, density):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(5, 8, 2, 5, 5, generator=g) < density
    target = torch.rand(5, 2, 5, 5, generator=g) < density * 0.5
    mask = torch.rand(5, 5, 5, generator=g) < 0.8
    metric = BestOfNIoU([1, 2, 4, 8], 2)
    metric.update(pred, target, mask)
    iou = metric.compute()
    for k in range(2):
        row = [v for v in iou[k].tolist() if not math.isnan(v)]
        assert all(b >= a - 1e-12 for a, b in zip(row, row[1:], strict=False))


def test_too_few_draws_is_an_error():
    pred, target, mask = _random_case(0, n=2)
    with pytest.raises(ValueError, match="need 4 draws"):
        BestOfNIoU([1, 4], 3).update(pred, target, mask)


def test_mean_cosine_is_eq_33_averaged_over_maps():
    g = torch.Generator().manual_seed(0)
    cos = torch.rand(3, 4, 6, 6, generator=g) * 2 - 1
    mask = torch.rand(3, 6, 6, generator=g) < 0.5
    mask[2] = False  # an empty mask: left out
    metric = MeanCosine()
    metric.update(cos, mask)
    expected = [cos[s, d][mask[s]].mean().item() for s in range(2) for d in range(4)]
    assert metric.compute() == pytest.approx(sum(expected) / len(expected))
    assert math.isnan(MeanCosine().compute())


def test_best_of_n_values():
    assert best_of_n_values(32) == [1, 2, 4, 8, 16, 32]
    assert best_of_n_values(1) == [1]
    assert best_of_n_values(6) == [1, 2, 4, 6]
