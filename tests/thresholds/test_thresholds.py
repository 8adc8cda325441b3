"""fit-thresholds: τ = −b/w of a balanced one-feature logistic regression per query."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fixtures.bench import (
    bench_make_workspace,
    bench_recipe,
    bench_scene_counts,
    bench_write_dataset,
)
from sklearn.linear_model import LogisticRegression

from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.taxonomy import Taxonomy
from bevbuild.thresholds import (
    HASHED_SECTIONS,
    Reservoir,
    fit_logistic_threshold,
    fit_thresholds,
)

# CARLA rows whose three levels contain the query (Appendix A), written out by hand so the
# test does not reuse Taxonomy.membership.
MEMBERS = {"road": [1, 24], "road marking": [24], "vegetation": [9], "drivable": [1, 24]}


def _future_counts(ws, split="train"):
    import zarr

    return np.asarray(zarr.open_group(str(ws.dataset(split)), mode="r")["future"][:])


def _independent_cells(counts, query, fraction):
    """cos(normalise(counts @ E), e_q) and membership of every observed cell, the long way."""
    tax = Taxonomy.load("carla")
    c = counts.reshape(-1, counts.shape[-1]).astype(np.float64)
    c = c[c.sum(1) > 0]
    dense = c @ tax.embedding_table.astype(np.float64)
    dense /= np.linalg.norm(dense, axis=1, keepdims=True)
    sim = dense @ tax.query_embedding(query).astype(np.float64)
    member = c[:, MEMBERS[query]].sum(1) / c.sum(1) >= fraction
    return sim, member


def test_tau_is_minus_b_over_w_of_an_independent_sklearn_fit(tmp_path):
    ws = bench_make_workspace(tmp_path)
    recipe = bench_recipe(thresholds={"queries": list(MEMBERS)})
    result = fit_thresholds(ws, recipe, progress=False)
    counts = _future_counts(ws)
    for query in MEMBERS:
        # Every observed cell is in the sample here (fewer than max_per_class of each).
        sim, member = _independent_cells(counts, query, 0.5)
        ref = LogisticRegression(class_weight="balanced", C=1e4, max_iter=1000)
        ref.fit(sim[:, None], member)
        tau_ref = -ref.intercept_[0] / ref.coef_[0, 0]
        got = result["queries"][query]
        assert got["n_pos"] == member.sum() and got["n_neg"] == (~member).sum()
        assert got["tau"] == pytest.approx(tau_ref, abs=2e-3)
        assert got["tau"] == pytest.approx(-got["b"] / got["w"], abs=1e-9)
    assert json.loads(ws.thresholds.read_text()) == result


def test_tau_matches_sklearn_on_the_same_subsample():
    rng = np.random.default_rng(3)
    member = rng.random(5000) < 0.3
    sim = np.where(member, rng.normal(0.6, 0.1, 5000), rng.normal(0.35, 0.1, 5000))
    fit = fit_logistic_threshold(sim, member, max_per_class=800, seed=11)
    # The same subsample, drawn independently: 800 of each class without replacement.
    pick = np.random.default_rng(11)
    pos, neg = np.flatnonzero(member), np.flatnonzero(~member)
    idx = np.sort(
        np.concatenate([pick.choice(pos, 800, replace=False), pick.choice(neg, 800, replace=False)])
    )
    ref = LogisticRegression(class_weight="balanced", C=1e4, max_iter=1000)
    ref.fit(sim[idx, None], member[idx])
    assert (fit.n_pos, fit.n_neg) == (800, 800)
    assert fit.tau == pytest.approx(-ref.intercept_[0] / ref.coef_[0, 0], abs=1e-4)


def test_separable_classes_put_tau_between_them():
    rng = np.random.default_rng(0)
    pos, neg = rng.uniform(0.6, 0.9, 300), rng.uniform(0.1, 0.4, 3000)
    fit = fit_logistic_threshold(np.r_[pos, neg], np.r_[np.ones(300), np.zeros(3000)] > 0)
    assert pos.min() > fit.tau > neg.max()
    assert fit.balanced_accuracy == 1.0 and fit.auc == 1.0


def test_class_balancing_moves_tau_towards_the_midpoint_on_an_imbalanced_set():
    rng = np.random.default_rng(1)
    n_pos, n_neg = 1000, 30000
    sim = np.r_[rng.normal(0.6, 0.08, n_pos), rng.normal(0.4, 0.08, n_neg)]
    member = np.r_[np.ones(n_pos), np.zeros(n_neg)] > 0
    balanced = fit_logistic_threshold(sim, member, max_per_class=10**6)
    plain = fit_logistic_threshold(sim, member, max_per_class=10**6, balanced=False)
    # Equal variances: the balanced boundary is the midpoint of the means; unweighted, the
    # rare positives pull the boundary up by σ²·ln(n_neg/n_pos)/(μ1 − μ0) ≈ 0.109.
    assert balanced.tau == pytest.approx(0.5, abs=0.01)
    assert plain.tau == pytest.approx(0.5 + 0.08**2 * np.log(n_neg / n_pos) / 0.2, abs=0.02)
    assert plain.tau > balanced.tau + 0.05


def test_same_seed_same_thresholds_and_the_seed_draws_the_sample(tmp_path):
    ws = bench_make_workspace(tmp_path)
    cfg = {"queries": ["road", "sidewalk"], "max_per_class": 300}
    a = fit_thresholds(ws, bench_recipe(seed=5, thresholds=cfg), progress=False)
    b = fit_thresholds(ws, bench_recipe(seed=5, thresholds=cfg), progress=False)
    c = fit_thresholds(ws, bench_recipe(seed=6, thresholds=cfg), progress=False)
    assert a["queries"] == b["queries"]
    assert a["queries"]["road"]["n_pos"] == 300 and a["queries"]["road"]["n_neg"] == 300
    assert a["queries"]["sidewalk"]["w"] != c["queries"]["sidewalk"]["w"]


def test_member_fraction_decides_which_cells_are_members(tmp_path):
    ws = bench_make_workspace(tmp_path)
    counts = _future_counts(ws)
    for fraction in (0.3, 0.5, 0.6):
        recipe = bench_recipe(thresholds={"queries": ["road marking"], "member_fraction": fraction})
        result = fit_thresholds(ws, recipe, progress=False)
        _, member = _independent_cells(counts, "road marking", fraction)
        assert result["queries"]["road marking"]["n_pos"] == member.sum()
        assert result["member_fraction"] == fraction


def test_recipe_hash_covers_the_hashed_sections_only(tmp_path):
    ws = bench_make_workspace(tmp_path)
    cfg = {"queries": ["road"], "max_per_class": 300}
    recipe = bench_recipe(thresholds=cfg)
    result = fit_thresholds(ws, recipe, progress=False)
    assert HASHED_SECTIONS == ("thresholds", "seed", "taxonomy", "embeddings")
    assert result["recipe_hash"] == recipe.section_hash(*HASHED_SECTIONS)
    other = bench_recipe(thresholds=cfg, benchmark={"samples": 3})  # a section not hashed
    assert other.section_hash(*HASHED_SECTIONS) == result["recipe_hash"]


def test_reservoir_keeps_the_smallest_keys_of_the_stream():
    rng = np.random.default_rng(0)
    keys = rng.random(50_000)
    values = np.arange(50_000, dtype=np.float32)
    res = Reservoir(1000)
    for lo in range(0, 50_000, 700):
        res.add(keys[lo : lo + 700], values[lo : lo + 700])
    expected = values[np.argsort(keys)[:1000]]
    np.testing.assert_array_equal(np.sort(res.result()), np.sort(expected))


def test_outputs_json_table_and_a_histogram_per_query(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path)
    rc = main(["-w", str(ws.root), "fit-thresholds", "--queries", "road, vegetation"])
    assert rc == 0
    data = json.loads(ws.thresholds.read_text())
    assert list(data["queries"]) == ["road", "vegetation"]
    assert set(data["queries"]["road"]) == {
        "tau", "w", "b", "n_pos", "n_neg", "balanced_accuracy", "f1", "auc"
    }  # fmt: skip
    assert data["embedding_model"] == "all-MiniLM-L6-v2" and data["member_fraction"] == 0.5
    assert data["dataset"]["split"] == "train"
    for name in ("road.png", "vegetation.png"):
        assert (ws.figures / "thresholds" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "road" in out and f"{data['queries']['road']['tau']:.4f}" in out


def test_default_queries_are_the_papers_six_and_dynamic():
    from bevbuild.recipe import Recipe

    assert Recipe().thresholds.queries == [
        "road", "road marking", "sidewalk", "vegetation", "static", "drivable", "dynamic"
    ]  # fmt: skip


def test_a_query_that_is_no_taxonomy_term_is_a_one_line_error(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path)
    rc = main(["-w", str(ws.root), "fit-thresholds", "--queries", "road,zebra crossing"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "'zebra crossing' is not a term of taxonomy 'carla'" in err
    assert "membership" in err and not ws.thresholds.exists()


def test_dense_dataset_without_labels_is_a_one_line_error(tmp_path, capsys):
    from bevbuild.workspace import Workspace

    ws = Workspace(tmp_path)
    present, future = bench_scene_counts(3, 16)
    bench_write_dataset(ws.dataset("train"), present, future, mode="dense")
    with pytest.raises(BevbuildError, match="class counts"):
        fit_thresholds(ws, bench_recipe(), progress=False)
    rc = main(["-w", str(ws.root), "fit-thresholds"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "dense embeddings without class labels" in err


def test_missing_dataset_names_the_stage_to_run(tmp_path, capsys):
    rc = main(["-w", str(tmp_path), "fit-thresholds"])
    assert rc == 2 and "run `bevbuild accumulate`" in capsys.readouterr().err


def test_taxonomy_query_marks_classes_above_tau(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path)
    assert main(["-w", str(ws.root), "fit-thresholds", "--queries", "road"]) == 0
    tau = json.loads(ws.thresholds.read_text())["queries"]["road"]["tau"]
    capsys.readouterr()
    assert main(["-w", str(ws.root), "taxonomy", "query", "road"]) == 0
    out = capsys.readouterr().out
    tax = Taxonomy.load("carla")
    above = tax.embedding_table @ tax.query_embedding("road") > tau
    assert f"τ = {tau:.4f}" in out
    assert out.count("member") - out.count("taxonomy member") == above.sum()
