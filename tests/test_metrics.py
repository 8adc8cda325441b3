"""Protocol-2 metrics against torchmetrics' binary Jaccard index, the joint selection by hand,
and the edge cases of docs/metrics.md."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchmetrics.classification import BinaryJaccardIndex

from bevbuild.metrics import (
    BestOfNIoU,
    MeanCosine,
    best_of_n_values,
    intersection_union,
    mean_iou,
    pooled_iou,
    sample_scores,
    select_draws,
)


def _random_case(seed, b=6, n=8, q=3, h=12, w=10):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(b, n, q, h, w, generator=g) < torch.rand(1, 1, q, 1, 1, generator=g)
    target = torch.rand(b, q, h, w, generator=g) < 0.4
    mask = torch.rand(b, h, w, generator=g) < 0.7
    return pred, target, mask


def _masks(mask):
    return {"all": mask, "unobs": mask}


def _reference_selection(pred, target, mask, n):
    """Per sample the draw among the first n with the best mean IoU over the queries present
    in the split (torchmetrics IoU per query; an empty union counts 1), lowest index on ties."""
    b, _, q = pred.shape[:3]
    present = [bool((target[:, k] & mask).any()) for k in range(q)]
    chosen = []
    for s in range(b):
        m = mask[s]
        best, best_score = 0, -1.0
        for d in range(n):
            per_query = []
            for k in range(q):
                if not present[k]:
                    continue
                p, t = pred[s, d, k][m], target[s, k][m]
                per_query.append(
                    1.0 if not (p | t).any() else BinaryJaccardIndex()(p.int(), t.int()).item()
                )
            score = sum(per_query) / len(per_query) if per_query else 0.0
            if score > best_score + 1e-12:
                best, best_score = d, score
        chosen.append(best)
    return chosen


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pooled_iou_is_torchmetrics_fed_the_whole_split(seed):
    """With one draw, the pooled IoU of a query is BinaryJaccardIndex over every masked cell
    of every sample at once; with n draws, over the cells of the selected draws."""
    pred, target, mask = _random_case(seed)
    metric = BestOfNIoU([1, 2, 4, 8], num_queries=3)
    metric.update(pred[:4], target[:4], _masks(mask[:4]))  # two updates: a streamed split
    metric.update(pred[4:], target[4:], _masks(mask[4:]))
    iou = metric.compute()["all"]
    for j, n in enumerate([1, 2, 4, 8]):
        chosen = _reference_selection(pred, target, mask, n)
        assert metric.selected()[:, j].tolist() == chosen
        for k in range(3):
            p = torch.cat([pred[s, chosen[s], k][mask[s]] for s in range(len(pred))])
            t = torch.cat([target[s, k][mask[s]] for s in range(len(pred))])
            ref = BinaryJaccardIndex()(p.int(), t.int()).item()
            assert iou[k, j].item() == pytest.approx(ref, abs=1e-6)


def test_joint_selection_by_hand():
    """Two queries, one sample, three draws on a 1x4 strip; every cell observed."""
    mask = torch.ones(1, 1, 4, dtype=torch.bool)
    target = torch.tensor([[[[1, 1, 0, 0]], [[0, 0, 1, 1]]]], dtype=torch.bool)  # (1, 2, 1, 4)
    pred = torch.zeros(1, 3, 2, 1, 4, dtype=torch.bool)
    pred[0, 0, 0, 0] = torch.tensor([1, 1, 0, 0])  # draw 0: query 0 perfect, query 1 empty
    pred[0, 1, 0, 0] = torch.tensor([1, 0, 0, 0])  # draw 1: 0.5 and 0.5
    pred[0, 1, 1, 0] = torch.tensor([0, 0, 1, 0])
    pred[0, 2, 0, 0] = torch.tensor([1, 1, 0, 0])  # draw 2: 1.0 and 0.5 (the best mean)
    pred[0, 2, 1, 0] = torch.tensor([0, 0, 0, 1])
    inter, union = intersection_union(pred, target, mask)
    scores = sample_scores(inter, union, torch.tensor([True, True]))
    assert scores[0].tolist() == pytest.approx([0.5, 0.5, 0.75])
    assert select_draws(scores, 1).tolist() == [0]
    assert select_draws(scores, 2).tolist() == [0]  # a tie goes to the lower index
    assert select_draws(scores, 3).tolist() == [2]
    # The per-query oracle would take draw 0 for query 0 and draw 1 or 2 for query 1; the
    # protocol takes draw 2 for both.
    metric = BestOfNIoU([1, 2, 3], 2)
    metric.update(pred, target, _masks(mask))
    iou = metric.compute()["all"]
    assert iou[:, 2].tolist() == pytest.approx([1.0, 0.5])
    assert iou[:, 0].tolist() == pytest.approx([1.0, 0.0])


def test_an_empty_union_counts_one_in_the_selection_only():
    # Query 1 has truth in sample 1 only; in sample 0 draw 1 paints it (a false positive).
    mask = torch.ones(2, 1, 2, dtype=torch.bool)
    target = torch.zeros(2, 2, 1, 2, dtype=torch.bool)
    target[:, 0, 0, 0] = True
    target[1, 1, 0, 1] = True
    pred = torch.zeros(2, 2, 2, 1, 2, dtype=torch.bool)
    pred[:, :, 0, 0, 0] = True  # query 0 right in every draw
    pred[0, 1, 1, 0, 1] = True  # sample 0, draw 1: query 1 false positive
    pred[1, :, 1, 0, 1] = True
    metric = BestOfNIoU([2], 2)
    metric.update(pred, target, _masks(mask))
    # Sample 0: draw 0 scores (1 + 1)/2 (query 1's empty union counts 1), draw 1 (1 + 0)/2.
    assert metric.selected()[:, 0].tolist() == [0, 0]
    iou = metric.compute()["all"]
    assert iou[1, 0].item() == pytest.approx(1.0)  # pooled: 1 / 1, the empty sample adds 0


def test_an_absent_query_is_left_out_of_miou_and_false_positives_count():
    mask = torch.ones(2, 3, 3, dtype=torch.bool)
    target = torch.zeros(2, 2, 3, 3, dtype=torch.bool)
    target[:, 0, :2] = True  # query 0 in both samples; query 1 nowhere
    pred = torch.zeros(2, 1, 2, 3, 3, dtype=torch.bool)
    pred[:, 0, 0, :1] = True  # half of query 0
    pred[1, 0, 1, 2, 2] = True  # a false positive of the absent query
    metric = BestOfNIoU([1], 2)
    metric.update(pred, target, _masks(mask))
    iou = metric.compute()["all"]
    assert iou[0, 0].item() == pytest.approx(0.5)
    assert math.isnan(iou[1, 0].item())  # absent: no value, whatever was predicted
    assert mean_iou(iou).item() == pytest.approx(0.5)
    # A present query with false positives on samples whose truth is empty: they count.
    target2 = target.clone()
    target2[0, 1, 0, 0] = True
    pred2 = pred.clone()
    pred2[0, 0, 1, 0, 0] = True
    metric = BestOfNIoU([1], 2)
    metric.update(pred2, target2, _masks(mask))
    assert metric.compute()["all"][1, 0].item() == pytest.approx(1 / 2)  # 1 / (1 + 1)


def test_cells_outside_the_mask_do_not_count():
    target = torch.zeros(1, 1, 2, 2, dtype=torch.bool)
    pred = torch.zeros(1, 1, 1, 2, 2, dtype=torch.bool)
    target[0, 0, 0, 0] = pred[0, 0, 0, 0, 0] = True
    pred[0, 0, 0, 1, 1] = True  # a false positive, outside the mask
    mask = torch.tensor([[[True, True], [True, False]]])
    metric = BestOfNIoU([1], 1)
    metric.update(pred, target, _masks(mask))
    assert metric.compute()["all"][0, 0].item() == 1.0


def test_pooled_iou_of_a_union_free_query_is_nan():
    inter = torch.zeros(2, 1, 1, dtype=torch.int64)
    assert math.isnan(pooled_iou(inter, inter, torch.zeros(2, dtype=torch.int64))[0].item())


@settings(max_examples=40, deadline=None)
# Some compiled dependency sets flush-to-zero in this process; no subnormals wanted anyway.
@given(seed=st.integers(0, 10_000), density=st.floats(0.0, 1.0, allow_subnormal=False))
def test_the_selected_score_never_decreases_with_n(seed, density):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(5, 8, 2, 5, 5, generator=g) < density
    target = torch.rand(5, 2, 5, 5, generator=g) < density * 0.5
    mask = torch.rand(5, 5, 5, generator=g) < 0.8
    inter, union = intersection_union(pred, target, mask)
    scores = sample_scores(inter, union, torch.tensor([True, True]))
    picked = [scores[torch.arange(5), select_draws(scores, n)] for n in (1, 2, 4, 8)]
    for a, b in zip(picked, picked[1:], strict=False):
        assert bool((b >= a).all())


def test_too_few_draws_is_an_error():
    pred, target, mask = _random_case(0, n=2)
    with pytest.raises(ValueError, match="need 4 draws"):
        BestOfNIoU([1, 4], 3).update(pred, target, _masks(mask))


def test_mean_cosine_is_eq_33_averaged_over_maps():
    g = torch.Generator().manual_seed(0)
    cos = torch.rand(3, 4, 6, 6, generator=g) * 2 - 1
    mask = torch.rand(3, 6, 6, generator=g) < 0.5
    mask[2] = False  # an empty mask: left out
    metric = MeanCosine()
    metric.update(torch.where(mask[:, None], cos, 0.0).sum(dim=(-2, -1)), mask.sum(dim=(-2, -1)))
    expected = [cos[s, d][mask[s]].mean().item() for s in range(2) for d in range(4)]
    assert metric.compute() == pytest.approx(sum(expected) / len(expected))
    assert math.isnan(MeanCosine().compute())


def test_best_of_n_values():
    assert best_of_n_values(32) == [1, 2, 4, 8, 16, 32]
    assert best_of_n_values(1) == [1]
    assert best_of_n_values(6) == [1, 2, 4, 6]


# ---- protocol 3: the set of draws ---------------------------------------------------------------


def _set_distance_reference(a, b, m):
    union = ((a | b) & m).sum().item()
    return 0.0 if union == 0 else 1.0 - (a & b & m).sum().item() / union


def test_pair_diversity_is_the_mean_over_pairs_of_one_minus_iou():
    from bevbuild.metrics import pair_counts, pair_diversity

    pred, _, mask = _random_case(11, b=1, n=7, q=3)
    pred, mask = pred[0], mask[0]
    pred[:, 2] = False  # a query no draw has: every pair counts 0
    got = pair_diversity(*pair_counts(pred, mask))
    for k in range(3):
        pairs = [(i, j) for i in range(7) for j in range(i + 1, 7)]
        want = sum(_set_distance_reference(pred[i, k], pred[j, k], mask) for i, j in pairs)
        assert got[k].item() == pytest.approx(want / len(pairs), abs=1e-12)
    assert got[2] == 0
    assert pair_diversity(*pair_counts(pred[:1], mask)).tolist() == [0.0, 0.0, 0.0]


def test_calibration_equals_scikit_learn_and_torchmetrics_with_p_on_the_bin_edges():
    from sklearn.metrics import brier_score_loss
    from torchmetrics.classification import BinaryCalibrationError

    from bevbuild.metrics import calibration_counts, expected_calibration_error

    g = torch.Generator().manual_seed(5)
    draws = torch.rand(10, 2, 20, 20, generator=g) < 0.45  # p = k / 10: every edge is hit
    target = torch.rand(2, 20, 20, generator=g) < 0.5
    mask = torch.rand(20, 20, generator=g) < 0.8
    p = draws.float().mean(dim=0)
    brier, bins = calibration_counts(p, target, mask)
    ece = expected_calibration_error(bins)
    cells = int(mask.sum())
    for k in range(2):
        pk, yk = p[k][mask], target[k][mask].int()
        assert brier[k].item() / cells == pytest.approx(brier_score_loss(yk, pk), abs=1e-12)
        want = BinaryCalibrationError(n_bins=10, norm="l1")(pk, yk).item()
        assert ece[k].item() == pytest.approx(want, abs=1e-6)


def test_sample_set_known_values():
    """N identical draws: diversity 0 and GED = 2·error; draws equal to the truth: 0
    everywhere, E[draw] 100 with sd 0."""
    from bevbuild.metrics import SampleSet, range_bands

    pred, target, mask = _random_case(2, b=3, n=1, q=2, h=8, w=8)
    unobs = mask & (torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(1)) < 0.5)
    bands = range_bands(8, 4.0)
    for draws_of in (lambda s: pred[s, 0].expand(4, -1, -1, -1), lambda s: target[s][None]):
        iou, sset = BestOfNIoU([1, 2, 4], 2), SampleSet(2, bands)
        for s in range(3):
            d = draws_of(s).expand(4, -1, -1, -1)
            masks = {"all": mask[s], "unobs": unobs[s]}
            iou.update(d[None], target[s][None], {m: v[None] for m, v in masks.items()})
            sset.update(d, target[s], masks)
        out = sset.compute(iou, ["a", "b"])["sample_set"]
        for m in ("all", "unobs"):
            assert out[m]["diversity"] == 0 and out[m]["spread_skill"] == 0
            assert out[m]["ged"] == pytest.approx(2 * out[m]["error"], abs=2e-6)
            assert out[m]["expected_miou_std"] == 0
        assert out["observed"]["diversity"] == 0
    for m in ("all", "unobs"):  # the last case: draws equal to the truth
        assert out[m]["error"] == 0 and out[m]["brier"] == 0 and out[m]["ece"] == 0
        assert out[m]["expected_miou"] == 100.0
