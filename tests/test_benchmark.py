"""benchmark: best-of-N scoring of methods against x*, the report, and the stage's errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr
from _fixtures_bench import (
    bench_copy_workspace,
    bench_make_workspace,
    bench_model_recipe,
    bench_recipe,
)
from torchmetrics.classification import BinaryJaccardIndex

from bevbuild import benchmark as bm
from bevbuild.baselines import nearest
from bevbuild.cli import main
from bevbuild.taxonomy import Taxonomy
from bevbuild.thresholds import fit_thresholds

QUERIES = ["road", "road marking", "sidewalk", "vegetation", "static", "drivable"]


@pytest.fixture(scope="module")
def scored_ws(tmp_path_factory):
    """A workspace with datasets and fitted thresholds, and the scoring inputs."""
    ws = bench_make_workspace(tmp_path_factory.mktemp("bm"))
    recipe = bench_recipe()
    fit_thresholds(ws, recipe, progress=False)
    return ws, recipe, bm._inputs(ws, recipe, QUERIES)


class _Recorder:
    """The evaluation pairs, remembering the last x* read so a test method can use it."""

    def __init__(self, pairs):
        self.pairs, self.future = pairs, None
        self.mode, self.embedding_table = pairs.mode, pairs.embedding_table

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, i):
        present, future = self.pairs[i]
        self.future = torch.einsum("chw,cd->dhw", future, self.embedding_table)
        return present, future


def _independent(ws, thresholds, fill=None):
    """Per query and mask: the mean IoU (%) of x (or fill(x)) against x* over the samples
    whose union is non-empty, each IoU by torchmetrics, and the mean cosine; from raw zarr."""
    g = zarr.open_group(str(ws.dataset("urban")), mode="r")
    table = np.asarray(g["embedding_table"][:], np.float64)
    tax = Taxonomy.load("carla")

    def dense(counts):
        d = counts.astype(np.float64) @ table
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        return np.divide(d, n, out=np.zeros_like(d), where=n > 0)

    iou = {q: {"all": [], "unobs": []} for q in QUERIES}
    cos = {"all": [], "unobs": []}
    for i in range(g["future"].shape[0]):
        x, xs = dense(g["present"][i]), dense(g["future"][i])
        if fill is not None:
            x = fill(x.transpose(2, 0, 1)).transpose(1, 2, 0)
        seen = np.any(xs != 0, -1)
        masks = {"all": seen, "unobs": seen & ~np.any(dense(g["present"][i]) != 0, -1)}
        for mask, m in masks.items():
            cos[mask].append(np.einsum("hwd,hwd->hw", x, xs)[m].mean())
            for q in QUERIES:
                e, tau = tax.query_embedding(q), thresholds["queries"][q]["tau"]
                t, p = torch.from_numpy(xs @ e > tau)[m], torch.from_numpy(x @ e > tau)[m]
                if (t | p).any():
                    iou[q][mask].append(BinaryJaccardIndex()(p.int(), t.int()).item())
    iou = {q: {k: 100 * np.mean(v) if v else None for k, v in d.items()} for q, d in iou.items()}
    return iou, {k: float(np.mean(v)) for k, v in cos.items()}


def _score(scored_ws, methods, samples=4, pairs=None, keep=0):
    ws, _, inputs = scored_ws
    pairs = pairs or bm._open_pairs(ws.dataset("urban"), 1)
    return bm.score_split(pairs, methods, inputs, samples, table=bm._table(pairs), keep=keep)


@pytest.mark.parametrize("baseline", ["present", "nearest"])
def test_baselines_score_as_an_independent_torchmetrics_computation(scored_ws, baseline):
    ws, _, inputs = scored_ws
    summary, _ = _score(scored_ws, {baseline: (bm.baseline_methods()[baseline], True)})
    got = summary[baseline]
    iou, cos = _independent(ws, inputs.thresholds, nearest if baseline == "nearest" else None)
    for q in QUERIES:
        for mask in ("all", "unobs"):
            ref = iou[q][mask]
            values = got["iou"][q][mask]
            assert len(values) == 3 and len(set(values)) == 1  # deterministic: same for all n
            if ref is None:
                assert values[0] is None
            else:
                assert values[0] == pytest.approx(ref, abs=1e-3)
    for mask in ("all", "unobs"):
        assert got["cosine"][mask] == pytest.approx(cos[mask], abs=1e-5)
        valid = [got["iou"][q][mask][0] for q in QUERIES if got["iou"][q][mask][0] is not None]
        assert got["miou"][mask][0] == pytest.approx(np.mean(valid), abs=1e-3)
    if baseline == "present":  # unobserved cells are zero vectors: never members
        assert all(got["iou"][q]["unobs"][0] in (0.0, None) for q in QUERIES)
        assert got["cosine"]["unobs"] == 0.0


def test_an_oracle_scores_100_and_best_of_n_takes_the_best_draw(scored_ws, monkeypatch):
    ws, _, _ = scored_ws
    pairs = _Recorder(bm._open_pairs(ws.dataset("urban"), 1))
    present = bm.baseline_methods()["present"]

    def oracle(_inp, _x, n):
        return pairs.future[None, None].expand(-1, n, -1, -1, -1)

    drawn = {"k": 0}

    def alternating(_inp, x, n):
        # Draw j (counted over the whole sample, across chunks) is x for j < 3, else x*.
        out = []
        for _ in range(n):
            out.append(x[0] if drawn["k"] % 8 < 3 else pairs.future)
            drawn["k"] += 1
        return torch.stack(out)[None]

    methods = {
        "oracle": (oracle, False),
        "present": (present, True),
        "alternating": (alternating, False),
    }
    summary, _ = _score(scored_ws, methods, samples=8, pairs=pairs)
    for q in QUERIES:
        assert summary["oracle"]["iou"][q]["all"] == [100.0] * 4
        alt, base = summary["alternating"]["iou"][q]["all"], summary["present"]["iou"][q]["all"]
        # n = 1, 2: only x drawn so far; n = 4, 8: x* among the draws.
        assert alt[:2] == pytest.approx(base[:2]) and alt[2:] == [100.0, 100.0]
    assert summary["oracle"]["cosine"]["all"] == pytest.approx(1.0, abs=1e-6)
    assert summary["oracle"]["seconds_per_sample"] >= 0
    # Drawing in chunks of 3 maps gives the same result.
    monkeypatch.setattr(bm, "MAP_BUDGET_BYTES", 3 * 4 * 384 * 32 * 32)
    drawn["k"] = 0
    chunked, _ = _score(scored_ws, methods, samples=8, pairs=pairs)
    assert chunked["alternating"]["iou"] == summary["alternating"]["iou"]


def test_the_report_has_the_table_layout_and_figures(scored_ws, tmp_path):
    ws, recipe, inputs = scored_ws
    methods = {k: (m, True) for k, m in bm.baseline_methods().items()}
    summary, examples = _score(scored_ws, methods, samples=32, keep=2)
    results = {
        "samples": 32,
        "n_values": [1, 2, 4, 8, 16, 32],
        "model": "baselines",
        "queries": QUERIES,
        "splits": {"urban": {"samples": 6, "methods": summary}},
    }
    table = bm._table(bm._open_pairs(ws.dataset("urban"), 1))
    bm.write_report(tmp_path / "r", recipe, results, inputs, {"urban": examples}, table)
    md = (tmp_path / "r" / "table.md").read_text().splitlines()
    head = next(line for line in md if line.startswith("| query"))
    assert head.split("|")[3:-1] == [
        " n = 1 ", " n = 2 ", " n = 4 ", " n = 8 ", " n = 16 ", " n = 32 ", " present ", " nearest "
    ]  # fmt: skip
    rows = [line for line in md if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 2 * (len(QUERIES) + 1)  # a row per query and mask, plus mIoU
    road_unobs = rows[1].split("|")
    assert road_unobs[2].strip() == "Unobs."
    assert road_unobs[-2].strip() == f"{summary['nearest']['iou']['road']['unobs'][0]:.2f}"
    for name in ("results.json", "curves-urban.png", "samples-urban.png", "recipe.toml"):
        assert (tmp_path / "r" / name).stat().st_size > 0
    assert json.loads((tmp_path / "r" / "results.json").read_text()) == results


def test_missing_inputs_name_the_stage_to_run(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path, train=4, evaluation=2, grid=16)
    recipe_args = ["-w", str(ws.root)]
    assert main([*recipe_args, "benchmark"]) == 2
    assert "run `bevbuild fit-thresholds`" in capsys.readouterr().err
    fit_thresholds(ws, bench_recipe(), progress=False)
    assert main([*recipe_args, "benchmark"]) == 2  # the quickstart's splits: no datasets
    assert "run `bevbuild accumulate`" in capsys.readouterr().err
    recipe = bench_recipe()
    with pytest.raises(Exception, match="run `bevbuild train`"):
        bm.benchmark(ws, recipe, progress=False)
    short = bench_recipe(thresholds={"queries": ["road"]})
    fit_thresholds(ws, short, progress=False)
    with pytest.raises(Exception, match="no threshold for 'road marking'"):
        bm.benchmark(ws, recipe, progress=False)


# ---- with a trained model ---------------------------------------------------------------------


def _best_of_n_reference(draws, future, present, q_emb, tau, n_values):
    """Per sample: {mask: (Q, len(n)) best-of-n IoU or NaN}, torchmetrics for each draw."""
    seen = (future != 0).any(0)
    masks = {"all": seen, "unobs": seen & ~(present != 0).any(0)}
    target = torch.einsum("dhw,qd->qhw", future, q_emb) > tau[:, None, None]
    pred = torch.einsum("ndhw,qd->nqhw", draws, q_emb) > tau[None, :, None, None]
    out = {}
    for mask, m in masks.items():
        table = torch.full((len(q_emb), len(n_values)), float("nan"), dtype=torch.float64)
        for k in range(len(q_emb)):
            t = target[k][m]
            for j, n in enumerate(n_values):
                if any(not (pred[d, k][m] | t).any() for d in range(n)):
                    continue
                table[k, j] = max(
                    BinaryJaccardIndex()(pred[d, k][m].int(), t.int()).item() for d in range(n)
                )
        out[mask] = table
    return out


def test_the_model_scores_as_an_independent_computation_of_its_draws(bench_trained):
    from bevbuild.dataset import BevDataset
    from bevbuild.model import load_predictor

    ws, recipe, _ = bench_trained
    results = json.loads((ws.report("tiny") / "results.json").read_text())
    predictor = load_predictor(ws.model("tiny"), device="cpu")
    inputs = bm._inputs(ws, recipe, QUERIES)
    counts = BevDataset(ws.dataset("urban"), mode="counts")
    table = counts.embedding_table
    model_in = BevDataset(ws.dataset("urban"), mode=predictor.input_mode)
    n_values = [1, 2, 4]
    torch.manual_seed(recipe.seed)  # the benchmark draws with the recipe's seed, in order
    per_sample, cosines = [], {"all": [], "unobs": []}
    for i in range(len(counts)):
        p, f = (torch.einsum("chw,cd->dhw", t, table) for t in counts[i])
        draws = predictor.sample(model_in[i][0][None], 4)[0]
        per_sample.append(
            _best_of_n_reference(draws, f, p, inputs.query_embeddings, inputs.tau, n_values)
        )
        seen = (f != 0).any(0)
        for mask, m in {"all": seen, "unobs": seen & ~(p != 0).any(0)}.items():
            cos = (draws * f).sum(1)
            cosines[mask] += [cos[d][m].mean().item() for d in range(4)]
    got = results["splits"]["urban"]["methods"]["hvae"]
    for mask in ("all", "unobs"):
        stacked = torch.stack([s[mask] for s in per_sample])  # (samples, Q, n)
        expected = 100 * torch.nanmean(stacked, dim=0)
        for k, q in enumerate(QUERIES):
            for j in range(len(n_values)):
                value = got["iou"][q][mask][j]
                if torch.isnan(expected[k, j]):
                    assert value is None
                else:
                    assert value == pytest.approx(expected[k, j].item(), abs=1e-3)
            assert got["scored"][q][mask] == (~torch.isnan(stacked[:, k])).sum(0).tolist()
        assert got["cosine"][mask] == pytest.approx(np.mean(cosines[mask]), abs=1e-5)
        # Best of more draws is never worse.
        miou = got["miou"][mask]
        assert all(b >= a - 1e-9 for a, b in zip(miou, miou[1:], strict=False))


def test_results_json_table_and_figures_of_a_benchmark(bench_trained):
    from bevbuild.model import load_predictor

    ws, recipe, stages = bench_trained
    assert [r.status for r in stages] == ["ran", "ran", "ran"]
    report = ws.report("tiny")
    results = json.loads((report / "results.json").read_text())
    assert results["samples"] == 4 and results["n_values"] == [1, 2, 4]
    assert results["hashes"]["model"] == load_predictor(ws.model("tiny"), "cpu").model_hash
    assert results["hashes"]["thresholds"] == bm.file_hash(ws.thresholds)
    assert results["hashes"]["datasets"]["urban"] == {"recipe_hash": "fixture", "samples": 3}
    split = results["splits"]["urban"]
    assert split["samples"] == 3 and set(split["methods"]) == {"hvae", "present", "nearest"}
    for method in split["methods"].values():
        assert set(method["iou"]) == set(QUERIES)
        for v in method["miou"]["all"] + method["miou"]["unobs"]:
            assert v is None or 0.0 <= v <= 100.0
    assert split["methods"]["hvae"]["seconds_per_sample"] > 0
    md = (report / "table.md").read_text()
    assert "## urban (3 samples)" in md and "| **mIoU** | All |" in md
    for name in ("curves-urban.png", "samples-urban.png", "unconditional.png"):
        assert (report / name).read_bytes()[:4] == b"\x89PNG"
    assert (report / "recipe.toml").is_file()


def test_benchmark_command_prints_the_table_and_max_samples_subsets(
    bench_trained, tmp_path, capsys
):
    ws, _, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    recipe = tmp_path / "recipe.toml"
    config = {"samples": 8, "figures": 0, "max_samples": 2}
    bench_model_recipe(benchmark=config).write_resolved(tmp_path)
    rc = main(["-w", str(ws.root), "-p", str(recipe), "benchmark", "--samples", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "urban: IoU (%) best of n" in out and "nearest" in out and "mIoU" in out
    results = json.loads((ws.report("tiny") / "results.json").read_text())
    assert results["samples"] == 2 and results["n_values"] == [1, 2]  # --samples wins
    split = results["splits"]["urban"]
    assert (split["samples"], split["dataset_samples"]) == (2, 3)  # max_samples
    for counts in split["methods"]["present"]["scored"].values():
        assert max(counts["all"]) <= 2
    md = (ws.report("tiny") / "table.md").read_text()
    assert "## urban (2 of 3 samples, evenly spaced)" in md
    assert f"{results['splits']['urban']['methods']['nearest']['miou']['all'][0]:.2f}" in out
    assert not (ws.report("tiny") / "unconditional.png").exists()  # figures = 0


def test_evenly_spaced_subsets():
    assert bm.evenly_spaced(10, 4) == [0, 3, 6, 9]
    assert bm.evenly_spaced(3, None) == bm.evenly_spaced(3, 5) == [0, 1, 2]
    assert bm.evenly_spaced(7, 1) == [0]


def test_a_query_without_a_threshold_names_the_reason(scored_ws, tmp_path):
    from bevbuild.workspace import Workspace

    ws, recipe, inputs = scored_ws
    data = json.loads(ws.thresholds.read_text())
    data["queries"].pop("road marking")
    data["skipped"] = {"road marking": "no member cells among the observed cells of split 'train'"}
    other = Workspace(tmp_path)
    other.thresholds.write_text(json.dumps(data))
    with pytest.raises(Exception, match="fit-thresholds found no member cells"):
        bm._inputs(other, recipe, QUERIES)


def test_a_dataset_the_model_cannot_read_is_an_error(bench_trained, tmp_path):
    from _fixtures_bench import bench_scene_counts, bench_write_dataset

    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    present, future = bench_scene_counts(2, 32)
    bench_write_dataset(ws.dataset("urban"), present, future, split="urban")
    with pytest.raises(Exception, match="dataset grid is 32 after downsampling, the model's 16"):
        bm.benchmark(ws, recipe, progress=False)


def test_head_draws_score_as_the_maps_they_project_to():
    """Scoring in the head's width channels equals scoring the projected D-channel maps."""
    g = torch.Generator().manual_seed(0)
    d, width, n, q, hw = 48, 8, 5, 3, 12
    draws = bm.HeadDraws(
        torch.randn(1, n, width, hw, hw, generator=g),
        torch.randn(d, width, generator=g),
        torch.randn(d, generator=g),
    )
    q_emb = torch.nn.functional.normalize(torch.randn(q, d, generator=g), dim=1)
    xs = torch.nn.functional.normalize(torch.randn(1, d, hw, hw, generator=g), dim=1)
    xs[..., :3] = 0  # unobserved cells of x*
    maps = draws.maps()
    assert maps.shape == (1, n, d, hw, hw)
    assert torch.allclose(maps.norm(dim=2), torch.ones(1, n, hw, hw), atol=1e-5)
    sims, cos = draws.scores(q_emb, xs)
    want_sims = torch.einsum("bndhw,qd->bnqhw", maps, q_emb)
    want_cos = (maps * xs[:, None]).sum(2)
    assert sims.shape == want_sims.shape and cos.shape == want_cos.shape
    assert torch.allclose(sims, want_sims, atol=1e-5)
    assert torch.allclose(cos, want_cos, atol=1e-5)
    assert torch.allclose(draws.maps(2), maps[:, :2], atol=1e-6)
