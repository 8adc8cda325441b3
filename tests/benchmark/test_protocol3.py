"""Protocol 3 (the set of draws) end to end: a third party's predictions store scored by
`bevbuild benchmark --predictions`, against an independent computation from the raw zarr
arrays and the store's draws (scikit-learn's Brier score, torchmetrics' calibration error,
plain numpy for the rest); the `jitter` control's documented behaviour; and the tables."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr
from fixtures.bench import (
    bench_copy_workspace,
    bench_dense,
    bench_make_workspace,
    bench_recipe,
    bench_reference_inputs,
)
from sklearn.metrics import brier_score_loss
from torchmetrics.classification import BinaryCalibrationError

from bevbuild import benchmark as bm
from bevbuild.baselines import nearest
from bevbuild.cli import main
from bevbuild.thresholds import fit_thresholds

QUERIES = ["road", "road marking", "sidewalk", "vegetation", "static", "drivable"]
DRAWS = 6


@pytest.fixture(scope="module")
def scored_ws(tmp_path_factory):
    """A workspace with datasets and fitted thresholds (tests must not write to it)."""
    ws = bench_make_workspace(tmp_path_factory.mktemp("p3"), train=12, evaluation=6, grid=16)
    fit_thresholds(ws, bench_recipe(), progress=False)
    return ws


def _iou_counts(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> tuple[int, int]:
    """Intersection and union of two boolean (H, W) maps inside m."""
    return int((a & b & m).sum()), int(((a | b) & m).sum())


def _distance(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    """1 − IoU of two boolean maps inside m, 0 when both are empty there."""
    inter, union = _iou_counts(a, b, m)
    return 0.0 if union == 0 else 1.0 - inter / union


def _pooled(preds, truth, masks, chosen, q) -> float:
    """Σ intersection / Σ union of query q over the samples, each with its chosen draw."""
    pairs = [
        _iou_counts(p[k][..., q], t[..., q], m)
        for p, t, m, k in zip(preds, truth, masks, chosen, strict=True)
    ]
    return sum(i for i, _ in pairs) / sum(u for _, u in pairs)


def _mask_figures(preds, truth, ms, keep) -> dict:
    """Protocol 3 on one mask, sample by sample and pair by pair."""
    n_draws, queries = len(preds[0]), range(len(QUERIES))
    pairs = [(k, j) for k in range(n_draws) for j in range(k + 1, n_draws)]
    error = np.zeros((len(preds), len(QUERIES)))
    div = np.zeros_like(error)
    for s, (p, t, m) in enumerate(zip(preds, truth, ms, strict=True)):
        for q in queries:
            error[s, q] = np.mean([_distance(p[k][..., q], t[..., q], m) for k in range(n_draws)])
            if pairs:
                div[s, q] = np.mean([_distance(p[k][..., q], p[j][..., q], m) for k, j in pairs])
    per_draw = np.full((len(QUERIES), n_draws), np.nan)
    brier, ece = np.full(len(QUERIES), np.nan), np.full(len(QUERIES), np.nan)
    for q in queries:
        if not keep[q]:
            continue
        for k in range(n_draws):
            per_draw[q, k] = _pooled(preds, truth, ms, [k] * len(preds), q)
        prob = np.concatenate(
            [p[..., q][:, m].mean(axis=0) for p, m in zip(preds, ms, strict=True)]
        )
        y = np.concatenate([t[..., q][m] for t, m in zip(truth, ms, strict=True)]).astype(int)
        brier[q] = brier_score_loss(y, prob)
        calibration = BinaryCalibrationError(n_bins=10, norm="l1")
        ece[q] = calibration(torch.from_numpy(prob), torch.from_numpy(y)).item()
    miou_k = np.nanmean(per_draw, axis=0)
    err, per_q_div = error.mean(axis=0), div.mean(axis=0)
    return {
        "keep": keep,
        "expected_miou": 100 * miou_k.mean(),
        "expected_miou_std": 100 * miou_k.std(),
        "error": np.mean(err[keep]),
        "diversity": np.mean(per_q_div[keep]),
        "brier": np.mean(brier[keep]),
        "ece": np.mean(ece[keep]),
        "per_q_error": err,
        "per_q_diversity": per_q_div,
        "per_q_brier": brier,
        "per_q_ece": ece,
    }


def _reference(ws, split, draws_of_sample):
    """Protocol 3 from the raw arrays: ({mask: figures}, {mask: [[band mIoU at n = 1, at
    n = N]]}). draws_of_sample(s) -> (N, H, W, D) float draws of dataset sample s."""
    g, table, e, tau = bench_reference_inputs(ws, split, QUERIES)
    truth, preds, masks = [], [], {"all": [], "unobs": [], "observed": []}
    for s in range(g["future"].shape[0]):
        xs = bench_dense(g["future"][s], table)
        x = bench_dense(g["present"][s], table)
        draws = np.asarray(draws_of_sample(s), np.float64)
        norm = np.linalg.norm(draws, axis=-1, keepdims=True)
        draws = np.divide(draws, norm, out=np.zeros_like(draws), where=norm > 0)
        seen, seen_x = np.any(xs != 0, -1), np.any(x != 0, -1)
        masks["all"].append(seen)
        masks["unobs"].append(seen & ~seen_x)
        masks["observed"].append(seen & seen_x)
        truth.append(xs @ e.T > tau)  # (H, W, Q)
        preds.append(draws @ e.T > tau)  # (N, H, W, Q)
    queries = range(len(QUERIES))

    def present(mask_list):
        return [any((t[..., q] & m).any() for t, m in zip(truth, mask_list, strict=True))
                for q in queries]  # fmt: skip

    out = {mask: _mask_figures(preds, truth, ms, present(ms)) for mask, ms in masks.items()}
    # By range, with the protocol's selected draw (All mask, present queries, empty union 1).
    keep_all = present(masks["all"])
    best = []
    for p, t, m in zip(preds, truth, masks["all"], strict=True):
        scores = [np.mean([1 - _distance(d[..., q], t[..., q], m) for q in queries if keep_all[q]])
                  for d in p]  # fmt: skip
        best.append(int(np.argmax(scores)))
    h = truth[0].shape[0]
    c = (np.arange(h) + 0.5 - h / 2) * float(g.attrs["resolution_m"])
    r = np.hypot(c[:, None], c[None, :])
    bands = [r < 16, (r >= 16) & (r < 32), r >= 32]
    ranges = {}
    for mask in ("all", "unobs"):
        ranges[mask] = []
        for band in bands:
            cells = [m & band for m in masks[mask]]
            row = []
            for chosen in ([0] * len(preds), best):
                vals = [
                    _pooled(preds, truth, cells, chosen, q)
                    for q in queries
                    if any((t[..., q] & b).any() for t, b in zip(truth, cells, strict=True))
                ]
                row.append(100 * np.mean(vals) if vals else None)
            ranges[mask].append(row)
    return out, ranges


def _write_store(tmp_path, ws, recipe_file, rng_seed=0):
    """export-inputs, then a third party's sampler: `nearest`'s fill of x plus random noise
    of a per-draw strength, so its draws differ where x is unobserved; float16 (S, N, H, W, D)."""
    args = ["-w", str(ws.root), "-p", recipe_file]
    assert main([*args, "export-inputs", "--split", "urban", str(tmp_path / "in.zarr")]) == 0
    inputs = zarr.open_group(str(tmp_path / "in.zarr"), mode="r")
    rng = np.random.default_rng(rng_seed)
    x = inputs["present"][:].astype(np.float32)  # (S, H, W, D)
    draws = []
    for m in x:
        filled = nearest(m.transpose(2, 0, 1)).transpose(1, 2, 0)
        seen = np.any(m != 0, -1)[..., None]
        one = [np.where(seen, m, filled + rng.normal(0, 0.05 * (k + 1), filled.shape))
               for k in range(DRAWS)]  # fmt: skip
        draws.append(np.stack(one))
    root = zarr.open_group(str(tmp_path / "pred.zarr"), mode="w", zarr_format=3)
    root.attrs.update({"format": "bevbuild-pred/1", "name": "noisy"})
    group = root.create_group("urban")
    group.attrs["dataset_fingerprint"] = inputs.attrs["dataset_fingerprint"]
    group.create_array("draws", data=np.stack(draws).astype(np.float16))
    group.create_array("sample_id", data=inputs["sample_id"][:].astype(np.int64))
    return args, inputs["sample_id"][:], root


def test_every_protocol_3_figure_equals_an_independent_computation_of_the_stored_draws(
    scored_ws, tmp_path
):
    ws = bench_copy_workspace(scored_ws, tmp_path / "ws")
    bench_recipe(benchmark={"samples": DRAWS, "figures": 0}).write_resolved(tmp_path)
    args, ids, root = _write_store(tmp_path, ws, str(tmp_path / "recipe.toml"))
    assert main([*args, "benchmark", "--predictions", str(tmp_path / "pred.zarr")]) == 0
    results = json.loads((ws.report("noisy") / "results.json").read_text())
    assert results["protocol"] == "bevbuild-benchmark/3"
    method = results["splits"]["urban"]["methods"]["noisy"]
    stored = root["urban"]["draws"]
    row = {int(i): r for r, i in enumerate(ids.tolist())}
    ref, ranges = _reference(ws, "urban", lambda s: stored[row[s]].astype(np.float32))
    got = method["sample_set"]
    assert got["unobs"]["diversity"] > 0.01  # the draws differ: the comparison has work to do
    for mask in ("all", "unobs"):
        g, r = got[mask], ref[mask]
        for key in ("expected_miou", "expected_miou_std"):
            assert g[key] == pytest.approx(r[key], abs=1e-3), (mask, key)
        for key in ("diversity", "error", "brier", "ece"):
            assert g[key] == pytest.approx(r[key], abs=1e-5), (mask, key)
        assert g["ged"] == pytest.approx(2 * r["error"] - r["diversity"], abs=1e-5)
        assert g["spread_skill"] == pytest.approx(r["diversity"] / r["error"], abs=1e-4)
        for k, q in enumerate(QUERIES):
            pq = g["per_query"][q]
            if not r["keep"][k]:
                assert pq["error"] is None
                continue
            assert pq["error"] == pytest.approx(r["per_q_error"][k], abs=1e-5), (mask, q)
            assert pq["diversity"] == pytest.approx(r["per_q_diversity"][k], abs=1e-5), (mask, q)
            assert pq["brier"] == pytest.approx(r["per_q_brier"][k], abs=1e-5), (mask, q)
            assert pq["ece"] == pytest.approx(r["per_q_ece"][k], abs=1e-5), (mask, q)
        for band, want in zip(method["by_range"][mask], ranges[mask], strict=True):
            for value, expected in zip(band["miou"], want, strict=True):
                assert (value is None) == (expected is None)
                if expected is not None:
                    assert value == pytest.approx(expected, abs=1e-3)
    assert got["observed"]["diversity"] == pytest.approx(ref["observed"]["diversity"], abs=1e-5)
    # The n = 1 column of by_range over the whole grid is protocol 2's n = 1.
    assert method["by_range"]["n"] == [1, DRAWS]


def test_known_values_of_deterministic_baselines_and_of_jitter(scored_ws, tmp_path):
    """One draw: diversity 0, spread/skill 0, GED = 2·error, E[draw] = n = 1 with sd 0, p in
    {0, 1}. jitter, which only hedges around `nearest`'s fill, gains at best-of-N yet its
    expected single draw falls below `nearest`'s on the unobserved cells."""
    ws = bench_copy_workspace(scored_ws, tmp_path / "ws")
    recipe = bench_recipe(benchmark={"samples": 8, "figures": 0})
    results = bm.benchmark(ws, recipe, predictor="present", progress=False)
    methods = results["splits"]["urban"]["methods"]
    for name in ("present", "nearest"):
        for mask in ("all", "unobs"):
            s = methods[name]["sample_set"][mask]
            assert s["diversity"] == 0 and s["spread_skill"] == 0
            assert s["ged"] == pytest.approx(2 * s["error"], abs=2e-6)
            assert s["expected_miou"] == pytest.approx(methods[name]["miou"][mask][0], abs=1e-3)
            assert s["expected_miou_std"] == 0
            assert s["reliability"]["cells"][1:-1] == [0] * 9  # p is 0 or 1
    # present draws nothing unobserved: its Unobs. error is 1 wherever a query is present.
    assert methods["present"]["sample_set"]["unobs"]["error"] == pytest.approx(1.0)
    jitter, near = methods["jitter"], methods["nearest"]
    assert jitter["sample_set"]["unobs"]["diversity"] > 0
    assert jitter["miou"]["unobs"][-1] > jitter["miou"]["unobs"][0]
    assert jitter["sample_set"]["unobs"]["expected_miou"] < near["miou"]["unobs"][0]
    # x is kept where observed: its draws differ only where x has no observation.
    assert jitter["sample_set"]["observed"]["diversity"] == 0


def test_the_tables_show_the_set_of_draws_for_every_method(scored_ws, tmp_path):
    ws = bench_copy_workspace(scored_ws, tmp_path / "ws")
    recipe = bench_recipe(benchmark={"samples": 4, "figures": 0})
    results = bm.benchmark(ws, recipe, predictor="nearest", progress=False)
    table = (ws.report("nearest") / "table.md").read_text()
    assert "the set of draws (protocol 3)" in table
    assert "mIoU by distance from the sensor" in table
    for name in ("nearest", "present", "jitter"):
        assert f"| {name} | Unobs. |" in table
    ged = results["splits"]["urban"]["methods"]["jitter"]["sample_set"]["unobs"]["ged"]
    assert f"{ged:.3f}" in table
    assert (ws.report("nearest") / "reliability-urban.png").is_file()
