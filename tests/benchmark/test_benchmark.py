"""benchmark: protocol 2 for any predictor (the baselines, the HVAE, a predictor from outside
the package, an entry point, a predictions store), each against an independent computation
from the raw zarr arrays with torchmetrics; results.json, the report and the stage's errors."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
import torch
import zarr
from fixtures.bench import (
    bench_copy_workspace,
    bench_dense,
    bench_make_workspace,
    bench_model_recipe,
    bench_recipe,
    bench_reference_inputs,
)
from torchmetrics.classification import BinaryJaccardIndex

from bevbuild import benchmark as bm
from bevbuild.baselines import Jitter, nearest
from bevbuild.benchmark.inputs import evenly_spaced
from bevbuild.cli import main
from bevbuild.content import ContentHashes
from bevbuild.thresholds import fit_thresholds

QUERIES = ["road", "road marking", "sidewalk", "vegetation", "static", "drivable"]

# A predictor defined outside the package: draw j is the (pooled) x shifted by 1 - j coarse
# cells along W (draw 1 is x itself), so the best-of-n selection has work to do.
ROLL_MODULE = """
import torch


class Roll:
    downsample = 2

    def sample(self, x, n):
        return torch.stack([torch.roll(x, shifts=1 - j, dims=-1) for j in range(n)], dim=1)


class RollFine(Roll):
    downsample = 1


def make_fine():
    return RollFine()
"""


def _roll(x: np.ndarray, j: int) -> np.ndarray:
    """The Roll predictor's draw j of a (D, h, w) map, independently (numpy)."""
    return np.roll(x, 1 - j, axis=-1)


@pytest.fixture(scope="module")
def scored_ws(tmp_path_factory):
    """A workspace with datasets and fitted thresholds (tests must not write to it)."""
    ws = bench_make_workspace(tmp_path_factory.mktemp("bm"), train=12, evaluation=5, grid=16)
    fit_thresholds(ws, bench_recipe(), progress=False)
    return ws


@pytest.fixture
def roll_module(tmp_path, monkeypatch):
    """`rollmod` importable from a folder outside the package, as if on PYTHONPATH."""
    folder = tmp_path / "thirdparty"
    folder.mkdir()
    (folder / "rollmod.py").write_text(ROLL_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    return folder


def _ws_copy(ws, tmp_path):
    return bench_copy_workspace(ws, tmp_path / "ws")


def _recipe_file(tmp_path, **benchmark):
    config = {"samples": 4, "figures": 1, **benchmark}
    bench_recipe(benchmark=config).write_resolved(tmp_path)
    return str(tmp_path / "recipe.toml")


# ---- the independent computation ---------------------------------------------------------------


def _pool_counts(counts: np.ndarray, f: int) -> np.ndarray:
    h, w, c = counts.shape
    return counts.astype(np.float64).reshape(h // f, f, w // f, f, c).sum(axis=(1, 3))


def _protocol2(ws, split, draws_of, f=1, n_values=(1, 2, 4), indices=None):
    """Protocol 2 from the raw zarr arrays: draws_of(sample, x pooled (D, h, w)) -> (N, D, h, w)
    draws; upsampled nearest by f; joint selection by hand; pooled IoU by torchmetrics'
    BinaryJaccardIndex fed every cell of the split at once. Returns {mask: {query: [per n]}},
    {mask: [mIoU per n]} in percent (None: absent)."""
    g, table, e, tau = bench_reference_inputs(ws, split, QUERIES)
    indices = range(g["future"].shape[0]) if indices is None else indices
    truth, preds, masks = [], [], {"all": [], "unobs": []}
    for s in indices:
        xs = bench_dense(g["future"][s], table)
        x = bench_dense(g["present"][s], table)
        pooled = bench_dense(_pool_counts(g["present"][s], f), table).transpose(2, 0, 1)
        draws = np.asarray(draws_of(s, pooled), np.float64)
        draws = draws.repeat(f, axis=-2).repeat(f, axis=-1).transpose(0, 2, 3, 1)
        norm = np.linalg.norm(draws, axis=-1, keepdims=True)
        draws = np.divide(draws, norm, out=np.zeros_like(draws), where=norm > 0)
        seen = np.any(xs != 0, -1)
        masks["all"].append(seen)
        masks["unobs"].append(seen & ~np.any(x != 0, -1))
        truth.append(xs @ e.T > tau)  # (H, W, Q)
        preds.append(draws @ e.T > tau)  # (N, H, W, Q)
    q_range = range(len(QUERIES))
    seen_all = list(zip(truth, masks["all"], strict=True))
    present = [any((t[..., k] & m).any() for t, m in seen_all) for k in q_range]

    def iou(p, t):
        return BinaryJaccardIndex()(torch.from_numpy(p).int(), torch.from_numpy(t).int()).item()

    chosen = {}
    for n in n_values:
        picks = []
        for p, t, m in zip(preds, truth, masks["all"], strict=True):
            scores = []
            for d in range(min(n, len(p))):
                per = [
                    iou(p[d][m][:, k], t[m][:, k]) if (p[d][m][:, k] | t[m][:, k]).any() else 1.0
                    for k in q_range
                    if present[k]
                ]
                scores.append(np.mean(per) if per else 0.0)
            picks.append(int(np.argmax(scores)))  # the first maximum
        chosen[n] = picks
    out, miou = {}, {}
    for mask in ("all", "unobs"):
        out[mask], rows = {}, []
        for k, q in enumerate(QUERIES):
            vals = []
            for n in n_values:
                t = np.concatenate([t[mm][:, k] for t, mm in zip(truth, masks[mask], strict=True)])
                p = np.concatenate(
                    [p[c][mm][:, k] for p, c, mm in zip(preds, chosen[n], masks[mask], strict=True)]
                )
                vals.append(100 * iou(p, t) if t.any() else None)
            out[mask][q] = vals
            rows.append(vals)
        miou[mask] = [
            None
            if all(r[j] is None for r in rows)
            else float(np.mean([r[j] for r in rows if r[j] is not None]))
            for j in range(len(n_values))
        ]
    return out, miou


def _assert_equal(method: dict, ref, tol=1e-3):
    iou, miou = ref
    for mask in ("all", "unobs"):
        for q in QUERIES:
            for got, want in zip(method["iou"][q][mask], iou[mask][q], strict=True):
                assert (got is None) == (want is None), (q, mask)
                if want is not None:
                    assert got == pytest.approx(want, abs=tol), (q, mask)
        for got, want in zip(method["miou"][mask], miou[mask], strict=True):
            assert (got is None) == (want is None)
            if want is not None:
                assert got == pytest.approx(want, abs=tol)


# ---- baselines and protocol predictors -------------------------------------------------------


def test_baselines_score_as_an_independent_protocol_2_computation(scored_ws, tmp_path):
    ws = _ws_copy(scored_ws, tmp_path)
    results = bm.benchmark(ws, bench_recipe(benchmark={"samples": 4, "figures": 0}),
                           predictor="nearest", progress=False)  # fmt: skip
    methods = results["splits"]["urban"]["methods"]
    assert set(methods) == {"nearest", "present", "jitter"}
    _assert_equal(methods["present"], _protocol2(ws, "urban", lambda s, x: x[None]))
    ref = _protocol2(ws, "urban", lambda s, x: nearest(x)[None])
    _assert_equal(methods["nearest"], ref)
    # jitter, scored in the embedding table's span, against its own maps drawn in the same
    # order from the same seed (the recipe's), computed independently.
    control = Jitter(seed=0)
    ref = _protocol2(
        ws, "urban", lambda s, x: control.sample(torch.from_numpy(x).float()[None], 4)[0].numpy()
    )
    _assert_equal(methods["jitter"], ref)
    for q in QUERIES:  # one draw: the same value for every n
        assert len(set(methods["nearest"]["iou"][q]["all"])) == 1
    assert all(methods["present"]["iou"][q]["unobs"][0] in (0.0, None) for q in QUERIES)
    assert methods["present"]["cosine"]["unobs"] == 0.0


def test_a_predictor_drawing_present_scores_exactly_the_present_baseline(scored_ws, tmp_path):
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = bench_recipe(benchmark={"samples": 8, "figures": 0})
    reader = bm.inputs.SplitReader(ws.dataset("urban"))
    inputs = bm.inputs.read_inputs(ws, recipe, QUERIES)

    def copies(_i, x, _start, k):  # n identical draws, not declared deterministic
        return x[:, None].expand(-1, k, -1, -1, -1)

    methods = [
        bm.scoring.Method("copies", copies),
        bm.predictors.predictor_method("present", bm.predictors.baseline("present")),
    ]
    summary, _, _ = bm.scoring.score_split(reader, methods, inputs.queries, 8, list(range(5)))
    got, want = summary["copies"], summary["present"]
    for q in QUERIES:
        for mask in ("all", "unobs"):
            assert got["iou"][q][mask] == want["iou"][q][mask]
    assert got["miou"] == want["miou"]
    assert got["cosine"] == pytest.approx(want["cosine"], abs=1e-5)


def test_predictor_from_outside_the_package_scored_from_the_cli(
    scored_ws, tmp_path, roll_module, capsys
):
    """`bevbuild benchmark --predictor rollmod:Roll`: downsample 2, so x is pooled and the
    draws are upsampled; its numbers equal the independent protocol-2 computation."""
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path)
    assert main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictor", "rollmod:Roll"]) == 0
    out = capsys.readouterr().out
    assert "model n = 1" in out and "rollmod:Roll" in out
    results = json.loads((ws.report("rollmod-Roll") / "results.json").read_text())
    assert results["model"] == "rollmod:Roll" and results["downsample"] == 2
    assert results["predictor"]["class"] == "rollmod.Roll"
    ref = _protocol2(ws, "urban", lambda s, x: np.stack([_roll(x, j) for j in range(4)]), f=2)
    _assert_equal(results["splits"]["urban"]["methods"]["rollmod:Roll"], ref)
    # The selection matters: best of 4 beats the first draw on this predictor.
    miou = results["splits"]["urban"]["methods"]["rollmod:Roll"]["miou"]["all"]
    assert miou[-1] > miou[0]
    lat = results["splits"]["urban"]["methods"]["rollmod:Roll"]["latency"]
    assert lat["one_map"] > 0 and lat["batched_per_map"] > 0 and lat["n"] == 4


def test_a_zero_argument_factory_and_an_entry_point_name_a_predictor(
    scored_ws, tmp_path, roll_module, monkeypatch
):
    dist = roll_module / "rollpreds-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: rollpreds\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[bevbuild.predictors]\nroll-fine = rollmod:RollFine\n")
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = bench_recipe(benchmark={"samples": 2, "figures": 0})
    by_ep = bm.benchmark(ws, recipe, predictor="roll-fine", progress=False)
    by_factory = bm.benchmark(ws, recipe, predictor="rollmod:make_fine", progress=False)
    a = by_ep["splits"]["urban"]["methods"]["roll-fine"]
    b = by_factory["splits"]["urban"]["methods"]["rollmod:make_fine"]
    assert a["iou"] == b["iou"] and by_ep["downsample"] == 1
    ref = _protocol2(ws, "urban", lambda s, x: np.stack([_roll(x, j) for j in range(2)]),
                     n_values=(1, 2))  # fmt: skip
    _assert_equal(a, ref)
    assert (ws.report("roll-fine") / "results.json").is_file()


def test_predictions_store_round_trip_equals_the_predictor(scored_ws, tmp_path, roll_module):
    """export-inputs -> a third party writes draws with zarr -> validate -> benchmark
    --predictions gives the numbers of --predictor on the same draws."""
    from rollmod import RollFine

    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path, max_samples=4)
    args = ["-w", str(ws.root), "-p", recipe]
    assert main([*args, "export-inputs", "--split", "urban", str(tmp_path / "in.zarr")]) == 0
    inputs = zarr.open_group(str(tmp_path / "in.zarr"), mode="r")
    assert inputs.attrs["format"] == "bevbuild-inputs/1"
    assert inputs.attrs["dataset_fingerprint"] == ContentHashes().of(ws.dataset("urban"))
    ids = inputs["sample_id"][:]
    assert ids.tolist() == evenly_spaced(5, 4)
    # The third party: float16 x in, float16 draws out (S, N, H, W, D), ids in another order.
    root = zarr.open_group(str(tmp_path / "pred.zarr"), mode="w", zarr_format=3)
    root.attrs.update({"format": "bevbuild-pred/1", "name": "roll-offline"})
    group = root.create_group("urban")
    group.attrs["dataset_fingerprint"] = inputs.attrs["dataset_fingerprint"]
    order = np.arange(len(ids))[::-1]
    x = torch.from_numpy(inputs["present"][:][order].astype(np.float32)).permute(0, 3, 1, 2)
    draws = RollFine().sample(x, 4).permute(0, 1, 3, 4, 2).numpy().astype(np.float16)
    group.create_array("draws", data=draws)
    group.create_array("sample_id", data=ids[order].astype(np.int64))
    assert main([*args, "validate", str(tmp_path / "pred.zarr")]) == 0
    assert main([*args, "validate", str(tmp_path / "in.zarr")]) == 0  # the inputs, too
    pred = ["benchmark", "--predictions", str(tmp_path / "pred.zarr")]
    assert main([*args, *pred, "--model", "tiny"]) == 2  # a store is scored as it is
    assert main([*args, *pred]) == 0
    stored = json.loads((ws.report("roll-offline") / "results.json").read_text())
    assert main([*args, "benchmark", "--predictor", "rollmod:RollFine"]) == 0
    live = json.loads((ws.report("rollmod-RollFine") / "results.json").read_text())
    a = stored["splits"]["urban"]["methods"]["roll-offline"]
    b = live["splits"]["urban"]["methods"]["rollmod:RollFine"]
    # float16 maps could flip a cell lying within rounding of τ; on these scenes none does.
    assert a["iou"] == b["iou"] and a["miou"] == b["miou"]
    assert stored["splits"]["urban"]["samples"] == 4


def test_a_store_of_one_of_the_evaluation_splits_is_scored_on_it(scored_ws, tmp_path, capsys):
    """The documented flow (export-inputs --split urban, draws for urban, validate,
    benchmark --predictions) on a recipe with two evaluation splits scores urban; draws
    equal to x score exactly the `present` baseline."""
    from fixtures.bench import bench_scene_counts, bench_write_dataset

    ws = _ws_copy(scored_ws, tmp_path)
    p, f = bench_scene_counts(3, 16, seed=7)
    bench_write_dataset(ws.dataset("highway"), p, f, split="highway")
    splits = {"train": ["train-seq"], "urban": ["urban-seq"], "highway": ["highway-seq"]}
    bench_recipe(splits=splits, benchmark={"samples": 4, "figures": 0}).write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml")]
    assert main([*args, "export-inputs", "--split", "urban", str(tmp_path / "in.zarr")]) == 0
    inputs = zarr.open_group(str(tmp_path / "in.zarr"), mode="r")

    def store(name, group):
        root = zarr.open_group(str(tmp_path / name), mode="w", zarr_format=3)
        root.attrs.update({"format": "bevbuild-pred/1", "name": "copy-x"})
        g = root.create_group(group)
        g.attrs["dataset_fingerprint"] = inputs.attrs["dataset_fingerprint"]
        g.create_array("draws", data=inputs["present"][:][:, None])  # N = 1: x itself
        g.create_array("sample_id", data=inputs["sample_id"][:])
        return str(tmp_path / name)

    good = store("pred.zarr", "urban")
    assert main([*args, "validate", good]) == 0
    assert main([*args, "benchmark", "--predictions", good]) == 0
    results = json.loads((ws.report("copy-x") / "results.json").read_text())
    assert list(results["splits"]) == ["urban"]
    methods = results["splits"]["urban"]["methods"]
    assert methods["copy-x"]["miou"]["all"] == methods["present"]["miou"]["all"]
    capsys.readouterr()
    train = store("train.zarr", "train")
    assert main([*args, "validate", train]) == 2  # validate says what benchmark refuses
    assert "split 'train': not an evaluation split (urban, highway)" in capsys.readouterr().err
    assert main([*args, "benchmark", "--predictions", train]) == 2
    err = capsys.readouterr().err
    assert "split 'train' is not an evaluation split of the recipe (urban, highway)" in err
    assert len(err.strip().splitlines()) == 1


def test_a_store_named_dot_dot_writes_its_report_inside_reports(scored_ws, tmp_path):
    """A store's `name` attribute is anyone's text: '..' once made the report folder the
    workspace itself (replaced by the report's temporary folder)."""
    from bevbuild.benchmark.predictors import report_name

    assert [report_name(s) for s in ("..", ".", "", "../x", ".hidden", "a:b")] == [
        "unnamed", "unnamed", "unnamed", "-x", "hidden", "a-b"
    ]  # fmt: skip
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path)
    args = ["-w", str(ws.root), "-p", recipe]
    assert main([*args, "export-inputs", "--split", "urban", str(tmp_path / "in.zarr")]) == 0
    inputs = zarr.open_group(str(tmp_path / "in.zarr"), mode="r")
    root = zarr.open_group(str(tmp_path / "pred.zarr"), mode="w", zarr_format=3)
    root.attrs.update({"format": "bevbuild-pred/1", "name": ".."})
    g = root.create_group("urban")
    g.attrs["dataset_fingerprint"] = inputs.attrs["dataset_fingerprint"]
    g.create_array("draws", data=inputs["present"][:][:, None])
    g.create_array("sample_id", data=inputs["sample_id"][:])
    before = sorted(p.name for p in ws.root.iterdir())
    assert main([*args, "benchmark", "--predictions", str(tmp_path / "pred.zarr")]) == 0
    assert (ws.report("unnamed") / "results.json").is_file()
    assert sorted(p.name for p in ws.root.iterdir()) == sorted({*before, "reports"})
    assert ws.dataset("urban").is_dir() and ws.thresholds.is_file()


def test_validate_names_what_is_wrong_with_a_predictions_store(scored_ws, tmp_path, capsys):
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path)
    fingerprint = ContentHashes().of(ws.dataset("urban"))

    def store(name, shape=(5, 2, 16, 16, 384), ids=range(5), fp=fingerprint):
        root = zarr.open_group(str(tmp_path / name), mode="w", zarr_format=3)
        root.attrs["format"] = "bevbuild-pred/1"
        g = root.create_group("urban")
        g.attrs["dataset_fingerprint"] = fp
        g.create_array("draws", data=np.ones(shape, np.float16))  # every chunk written
        g.create_array("sample_id", data=np.asarray(list(ids), np.int64))
        return str(tmp_path / name)

    cases = {
        store("shape.zarr", shape=(5, 2, 16, 384)): "expected (S, N, H, W, D)",
        store("dim.zarr", shape=(5, 2, 16, 16, 8)): "D = 8, the dataset's embeddings 384",
        store("grid.zarr", shape=(5, 2, 5, 5, 384)): "5x5 cells",
        store("ids.zarr", shape=(4, 2, 16, 16, 384), ids=range(4)): "missing [4]",
        store("fp.zarr", fp="0123"): "dataset_fingerprint '0123'",
    }
    for path, message in cases.items():
        assert main(["-w", str(ws.root), "-p", recipe, "validate", path]) == 2
        err = capsys.readouterr().err
        assert message in err, (path, err)
        assert "Traceback" not in err
        rc = main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictions", path])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and message in err
    good = store("good.zarr")
    assert main(["-w", str(ws.root), "-p", recipe, "validate", good]) == 0
    assert "valid bevbuild-pred/1" in capsys.readouterr().out
    # Two draws stored, eight asked for.
    rc = main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictions", good, "-n", "8"])
    assert rc == 2 and "holds 2 draws per sample" in capsys.readouterr().err


def test_bad_predictor_specs_are_one_line_errors(scored_ws, tmp_path, roll_module, capsys):
    ws = _ws_copy(scored_ws, tmp_path)
    (roll_module / "badmod.py").write_text(
        "import torch\nclass Wrong:\n    def sample(self, x, n):\n        return x\n"
    )
    recipe = _recipe_file(tmp_path)
    cases = {
        "nosuch": "no predictor 'nosuch'",
        "nosuchmod:X": "cannot import 'nosuchmod'",
        "rollmod:Nope": "has no attribute 'Nope'",
        "rollmod:torch": "has no sample(x, n) method",
        "badmod:Wrong": "returned draws of shape (1, 384, 16, 16), expected (1, 4, 384, 16, 16)",
    }
    for spec, message in cases.items():
        assert main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictor", spec]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err


# ---- thresholds.json -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["queries"]["road"].update(tau=float("nan")), "key 'queries.road.tau'"),
        (lambda d: d["queries"]["road"].update(tau="0.5"), "key 'queries.road.tau'"),
        (lambda d: d["queries"]["road"].pop("tau") and None, "key 'queries.road.tau' is missing"),
        (lambda d: d["queries"]["road"].update(tau=3.0), "key 'queries.road.tau'"),
        (lambda d: [d], "not a JSON object of thresholds"),
    ],
    ids=["nan", "string", "missing", "out-of-range", "list"],
)
def test_bad_thresholds_are_one_line_errors_everywhere(scored_ws, tmp_path, capsys, edit, message):
    ws = _ws_copy(scored_ws, tmp_path)
    data = json.loads(ws.thresholds.read_text())
    data = edit(data) or data
    ws.thresholds.write_text(json.dumps(data))  # json writes NaN as the literal NaN
    recipe = _recipe_file(tmp_path)
    base = ["-w", str(ws.root), "-p", recipe]
    commands = [
        ["benchmark", "--predictor", "present"],
        ["show", str(ws.dataset("urban")), "-q", "road", "--out", str(tmp_path / "s.png")],
        ["taxonomy", "query", "road"],
    ]
    for command in commands:
        assert main([*base, *command]) == 2, command
        err = capsys.readouterr().err
        assert message in err and str(ws.thresholds) in err, (command, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_an_absent_query_is_null_and_results_json_is_strict(scored_ws, tmp_path):
    """Vegetation removed from the urban ground truth: absent there, null in results.json for
    every method and n, left out of mIoU, and `—` in the table."""
    from fixtures.bench import VEGETATION, bench_scene_counts, bench_write_dataset

    ws = _ws_copy(scored_ws, tmp_path)
    present, future = bench_scene_counts(4, 16, seed=7)
    for counts in (present, future):
        counts[..., 1] += counts[..., VEGETATION]  # vegetation cells become road
        counts[..., VEGETATION] = 0
    bench_write_dataset(ws.dataset("urban"), present, future, split="urban")
    results = bm.benchmark(ws, bench_recipe(benchmark={"samples": 2, "figures": 0}),
                           predictor="nearest", progress=False)  # fmt: skip
    split = results["splits"]["urban"]
    assert "vegetation" in split["absent"]["all"] and "vegetation" in split["absent"]["unobs"]
    for method in split["methods"].values():
        assert method["iou"]["vegetation"] == {"all": [None, None], "unobs": [None, None]}
        others = [method["iou"][q]["all"][0] for q in QUERIES if q != "vegetation"]
        assert method["miou"]["all"][0] == pytest.approx(np.mean(others), abs=1e-3)
    text = (ws.report("nearest") / "results.json").read_text()

    def no_constants(name):
        raise AssertionError(f"{name} in results.json")

    json.loads(text, parse_constant=no_constants)
    assert "| vegetation | All | — |" in (ws.report("nearest") / "table.md").read_text()


def test_odometry_fallback_is_warned_and_recorded(scored_ws, tmp_path, capsys):
    ws = _ws_copy(scored_ws, tmp_path)
    group = zarr.open_group(str(ws.dataset("urban")), mode="r+")
    group.attrs["odometry_fallback"] = ["urban-seq"]
    recipe = _recipe_file(tmp_path)
    assert main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictor", "present"]) == 0
    assert "odometry fell back to ground-truth poses for urban-seq" in capsys.readouterr().err
    results = json.loads((ws.report("present") / "results.json").read_text())
    assert results["odometry_fallback"] == {"urban": ["urban-seq"]}
    assert results["splits"]["urban"]["odometry_fallback"] == ["urban-seq"]


# ---- the workspace's model --------------------------------------------------------------------


def test_the_hvae_scores_as_an_independent_computation_of_its_draws(bench_trained):
    from bevbuild.model import load_predictor
    from bevbuild.model.data import BevDataset
    from bevbuild.model.predictor import HVAEPredictor

    ws, recipe, _ = bench_trained
    results = json.loads((ws.report("tiny") / "results.json").read_text())
    predictor = HVAEPredictor(load_predictor(ws.model("tiny"), device="cpu"))
    dense = BevDataset(ws.dataset("urban"), downsample=predictor.downsample, mode="dense")
    torch.manual_seed(recipe.seed)  # the benchmark draws with the recipe's seed, in order
    draws = {s: predictor.sample(dense[s][0][None], 4)[0].numpy() for s in range(len(dense))}
    ref = _protocol2(ws, "urban", lambda s, x: draws[s], f=predictor.downsample)
    _assert_equal(results["splits"]["urban"]["methods"]["tiny"], ref, tol=1e-2)


def test_results_json_identifies_what_was_scored(bench_trained):
    from bevbuild import __version__
    from bevbuild.model import load_predictor
    from bevbuild.thresholds_file import thresholds_hash

    ws, recipe, stages = bench_trained
    assert [r.status for r in stages] == ["ran", "ran", "ran"]
    report = ws.report("tiny")
    results = json.loads((report / "results.json").read_text())
    loaded = load_predictor(ws.model("tiny"), "cpu")
    assert results["protocol"] == "bevbuild-benchmark/3" and results["version"] == __version__
    assert results["recipe_hash"] == recipe.section_hash()
    assert results["samples"] == 4 and results["n_values"] == [1, 2, 4]
    identity = results["predictor"]["identity"]
    assert identity["checkpoint_hash"] == loaded.model_hash == results["hashes"]["model"]
    assert identity["step"] == loaded.step == 6
    assert identity["train_limit"] == {"steps": 6, "minutes": None}
    assert identity["temperature"] == results["temperature"] == 1.0
    assert results["runtime"]["torch"] == torch.__version__
    assert results["runtime"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert results["hashes"]["thresholds"] == thresholds_hash(ws.thresholds)
    assert results["hashes"]["datasets"]["urban"] == {
        "content_hash": ContentHashes().of(ws.dataset("urban")),
        "recipe_hash": "fixture",
        "samples": 3,
    }
    assert results["odometry_fallback"] == {"urban": []}
    split = results["splits"]["urban"]
    assert split["samples"] == 3
    assert set(split["methods"]) == {"tiny", "present", "nearest", "jitter"}
    assert split["methods"]["tiny"]["seconds_per_sample"] > 0
    md = (report / "table.md").read_text()
    assert "## urban (3 samples)" in md and "| **mIoU** | All |" in md
    head = "| split | mask | model n = 1 | present | nearest | jitter | model n = 4 | gain |"
    assert head + " model E[draw] | GED | Brier |" in md
    for name in (
        "curves-urban.png",
        "samples-urban.png",
        "unconditional.png",
        "reliability-urban.png",
    ):
        assert (report / name).read_bytes()[:4] == b"\x89PNG"
    assert (report / "recipe.toml").is_file()


def test_results_json_records_the_limit_the_model_was_trained_to(bench_trained, tmp_path):
    """Not the recipe's [train] limit: a model trained further from the CLI says so."""
    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    recipe.write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml")]
    assert main([*args, "train", "--steps", "8", "--resume", "-q"]) == 0
    model_json = json.loads((ws.model("tiny") / "model.json").read_text())
    assert model_json["train_limit"] == {"steps": 8, "minutes": None}
    results = bm.benchmark(ws, recipe, samples=1, progress=False)  # recipe: steps = 6
    identity = results["predictor"]["identity"]
    assert identity["step"] == 8 and identity["train_limit"] == {"steps": 8, "minutes": None}


def test_benchmark_command_prints_the_summary_and_max_samples_subsets(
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
    assert "at n = 1 against the baselines; best-of-N beside it" in out  # as table.md says
    assert "urban: IoU (%) best of n" in out
    results = json.loads((ws.report("tiny") / "results.json").read_text())
    assert results["samples"] == 2 and results["n_values"] == [1, 2]  # --samples wins
    split = results["splits"]["urban"]
    assert (split["samples"], split["dataset_samples"]) == (2, 3)  # max_samples
    md = (ws.report("tiny") / "table.md").read_text()
    assert "## urban (2 of 3 samples, evenly spaced)" in md
    assert f"{split['methods']['nearest']['miou']['all'][0]:.2f}" in out
    assert not (ws.report("tiny") / "unconditional.png").exists()  # figures = 0


def test_missing_inputs_name_the_stage_to_run(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path, train=4, evaluation=2, grid=16)
    assert main(["-w", str(ws.root), "benchmark"]) == 2
    assert "run `bevbuild fit-thresholds`" in capsys.readouterr().err
    fit_thresholds(ws, bench_recipe(), progress=False)
    assert main(["-w", str(ws.root), "benchmark"]) == 2  # the quickstart's splits: no datasets
    assert "run `bevbuild accumulate`" in capsys.readouterr().err
    recipe = bench_recipe()
    with pytest.raises(Exception, match="run `bevbuild train`"):
        bm.benchmark(ws, recipe, progress=False)
    short = bench_recipe(thresholds={"queries": ["road"]})
    fit_thresholds(ws, short, progress=False)
    with pytest.raises(Exception, match="no threshold for 'road marking'"):
        bm.benchmark(ws, recipe, progress=False)


def test_a_dataset_the_model_cannot_read_is_an_error(bench_trained, tmp_path):
    from fixtures.bench import bench_scene_counts, bench_write_dataset

    ws, recipe, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    present, future = bench_scene_counts(2, 32)
    bench_write_dataset(ws.dataset("urban"), present, future, split="urban")
    with pytest.raises(Exception, match="dataset grid is 32 after downsampling, the model's 16"):
        bm.benchmark(ws, recipe, progress=False)


def test_evenly_spaced_subsets():
    assert evenly_spaced(10, 4) == [0, 3, 6, 9]
    assert evenly_spaced(3, None) == evenly_spaced(3, 5) == [0, 1, 2]
    assert evenly_spaced(7, 1) == [0]


def test_head_draws_score_as_the_maps_they_project_to():
    """Scoring in the head's K channels equals scoring the projected D-channel maps."""
    g = torch.Generator().manual_seed(0)
    d, width, n, q, hw = 48, 8, 5, 3, 12
    draws = bm.scoring.HeadDraws(
        torch.randn(1, n, width, hw, hw, generator=g),
        torch.randn(d, width, generator=g),
        torch.randn(d, generator=g),
    )
    q_emb = torch.nn.functional.normalize(torch.randn(q, d, generator=g), dim=1)
    sums = torch.randn(2, d, hw, hw, generator=g)
    maps = draws.maps()
    assert torch.allclose(maps.norm(dim=2), torch.ones(1, n, hw, hw), atol=1e-5)
    sims, dots = draws.scores(q_emb, sums)
    plain_sims, plain_dots = bm.scoring.plain_scores(maps, q_emb, sums)
    assert torch.allclose(sims, plain_sims, atol=1e-5)
    assert torch.allclose(dots, plain_dots, atol=1e-3)
    want = torch.einsum("ndhw,mdhw->nm", maps[0], sums)
    assert torch.allclose(dots[0], want, atol=1e-3)


def test_the_hvae_predictor_reads_dense_maps_as_its_counts_input(bench_trained):
    """A counts model's first convolution gives the same draws on the dense map."""
    from bevbuild.model import load_predictor
    from bevbuild.model.data import BevDataset
    from bevbuild.model.predictor import HVAEPredictor

    ws, _, _ = bench_trained
    raw = load_predictor(ws.model("tiny"), device="cpu")
    counts = BevDataset(ws.dataset("urban"), mode="counts")[0][0][None]
    dense = BevDataset(ws.dataset("urban"), mode="dense")[0][0][None]
    torch.manual_seed(0)
    a = raw.sample(counts, 2)
    torch.manual_seed(0)
    b = HVAEPredictor(raw).sample(dense, 2)
    assert torch.allclose(a, b, atol=1e-4)


def test_the_worked_example_of_the_docs_is_scored_from_the_cli(scored_ws, tmp_path, monkeypatch):
    """The worked example of docs/benchmarking-your-model.md, as written there."""
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "docs" / "benchmarking-your-model.md").read_text()
    code = doc.split("```python\n", 1)[1].split("```", 1)[0]
    folder = tmp_path / "mypkg"
    folder.mkdir()
    (folder / "__init__.py").write_text("")
    (folder / "world_model.py").write_text(textwrap.dedent(code))
    monkeypatch.syspath_prepend(str(tmp_path))
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path)
    spec = "mypkg.world_model:Blur"
    assert main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictor", spec]) == 0
    results = json.loads((ws.report("mypkg.world_model-Blur") / "results.json").read_text())
    assert results["splits"]["urban"]["methods"][spec]["miou"]["all"][0] is not None


def test_export_inputs_errors_are_one_line(scored_ws, tmp_path, capsys):
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = _recipe_file(tmp_path)
    base = ["-w", str(ws.root), "-p", recipe, "export-inputs"]
    for split in ("nosuch", "train"):  # benchmark scores only the evaluation splits
        assert main([*base, "--split", split, str(tmp_path / "x.zarr")]) == 2
        err = capsys.readouterr().err
        assert f"split {split!r} is not an evaluation split of the recipe (urban)" in err
        assert len(err.strip().splitlines()) == 1
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([*base, "--split", "urban", str(blocker / "x.zarr")]) == 2
    err = capsys.readouterr().err
    assert "cannot write here" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.zarr").exists()


def test_export_inputs_keeps_an_existing_out_unless_forced_and_takes_no_lock(
    scored_ws, tmp_path, capsys
):
    import subprocess
    import sys

    ws = _ws_copy(scored_ws, tmp_path)
    base = ["-w", str(ws.root), "-p", _recipe_file(tmp_path), "export-inputs", "--split", "urban"]
    out = tmp_path / "in.zarr"
    # A writer holds the workspace: export-inputs only reads it, so it still runs.
    code = (
        "import sys, time; from bevbuild.lock import acquire; acquire(sys.argv[1]);"
        " print('held', flush=True); time.sleep(120)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code, str(ws.root)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"held"
        assert main([*base, str(out)]) == 0
    finally:
        holder.kill()
        holder.wait()
    capsys.readouterr()
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main([*base, str(out)]) == 2  # an existing OUT is refused, untouched
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    zarr.open_group(str(out), mode="r+").attrs["split"] = "stale"
    assert main([*base, "--force", str(out)]) == 0  # replaced, whole
    assert zarr.open_group(str(out), mode="r").attrs["split"] == "urban"
    assert not list(tmp_path.glob(".in.zarr.tmp-*"))
    # --force never deletes a folder that is not a zarr store (a user's data).
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main([*base, "--force", str(mine)]) == 2
    assert "not a zarr store" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep"


def test_the_recipe_names_the_predictor(scored_ws, tmp_path, roll_module):
    ws = _ws_copy(scored_ws, tmp_path)
    recipe = bench_recipe(benchmark={"samples": 2, "figures": 0, "predictor": "rollmod:RollFine"})
    results = bm.benchmark(ws, recipe, progress=False)
    assert results["model"] == "rollmod:RollFine"
    methods = set(results["splits"]["urban"]["methods"])
    assert methods == {"rollmod:RollFine", "present", "nearest", "jitter"}
    # The command line wins over the recipe.
    assert bm.benchmark(ws, recipe, predictor="nearest", progress=False)["model"] == "nearest"


def test_run_prints_the_report_of_the_predictor_it_scored(
    bench_trained, tmp_path, roll_module, capsys
):
    """`bevbuild run` with `[benchmark] predictor` prints that predictor's table, not the
    trained model's, when the stage runs and when a rerun skips it."""
    ws, _, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    benchmark = {"samples": 2, "figures": 0, "predictor": "rollmod:RollFine"}
    bench_model_recipe(benchmark=benchmark).write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml"), "run", "--from", "benchmark"]
    for _ in range(2):  # the stage runs, then it is up to date
        assert main(args) == 0
        out = capsys.readouterr().out
        assert "'rollmod:RollFine' at n = 1 against the baselines" in out
        assert f"report: {ws.report('rollmod-RollFine')}/" in out and "'tiny'" not in out


def test_run_expects_the_report_of_the_predictor_it_scores(scored_ws, tmp_path, roll_module):
    """`bevbuild run` keys the benchmark stage by the report the named predictor writes, so a
    rerun with `[benchmark] predictor` set finds it and skips the stage."""
    from bevbuild.runner import STAGES

    ws = _ws_copy(scored_ws, tmp_path)
    stage = next(s for s in STAGES if s.name == "benchmark")
    recipe = bench_recipe(benchmark={"samples": 2, "figures": 0, "predictor": "rollmod:RollFine"})
    bm.benchmark(ws, recipe, progress=False)
    (expected,) = stage.outputs(ws, recipe)
    assert (expected / "results.json").is_file()
    assert stage.outputs(ws, bench_recipe())[0] == ws.report("hvae")


def test_train_samples_scores_random_originals_of_the_training_split(bench_trained, tmp_path):
    """[benchmark] train_samples adds split `train`: that many of its copy-0 samples, drawn
    by the documented generator, and the evaluation splits are scored as without it."""
    from bevbuild.benchmark.inputs import SplitReader, scored_indices

    ws, _, _ = bench_trained
    ws = bench_copy_workspace(ws, tmp_path / "ws")
    # Mark every other training sample an augmented copy: only originals may be drawn.
    copy = zarr.open_array(str(ws.dataset("train") / "copy"), mode="r+")
    marks = np.arange(copy.shape[0]) % 2
    copy[...] = marks.astype(copy.dtype)
    recipe = bench_model_recipe(benchmark={"samples": 2, "figures": 0, "train_samples": 5})
    assert recipe.benchmark_splits() == ["urban", "train"]
    originals = np.flatnonzero(marks == 0)
    expect = sorted(np.random.default_rng([recipe.seed, 3]).choice(originals, 5, replace=False))
    reader = SplitReader(ws.dataset("train"))
    assert scored_indices("train", reader, recipe) == [int(i) for i in expect]
    results = bm.benchmark(ws, recipe, progress=False)
    train = results["splits"]["train"]
    assert (train["samples"], train["dataset_samples"]) == (5, 16)
    assert train["selection"] == "random originals"
    md = (ws.report("tiny") / "table.md").read_text()
    assert "## train (5 of 16 samples, random originals)" in md
    plain = bm.benchmark(ws, bench_model_recipe(benchmark={"samples": 2, "figures": 0}),
                         progress=False)  # fmt: skip
    assert list(plain["splits"]) == ["urban"]
    for name, method in plain["splits"]["urban"]["methods"].items():  # timings aside
        other = results["splits"]["urban"]["methods"][name]
        assert {k: method[k] for k in ("iou", "miou", "cosine")} == {
            k: other[k] for k in ("iou", "miou", "cosine")
        }
    big = bench_model_recipe(benchmark={"samples": 1, "figures": 0, "train_samples": 100})
    assert scored_indices("train", reader, big) == [int(i) for i in originals]  # all 8


def test_validate_names_what_is_wrong_with_an_inputs_store(scored_ws, tmp_path, capsys):
    ws = _ws_copy(scored_ws, tmp_path)
    args = ["-w", str(ws.root), "-p", _recipe_file(tmp_path, max_samples=4)]
    out = tmp_path / "in.zarr"
    assert main([*args, "export-inputs", "--split", "urban", "-q", str(out)]) == 0
    assert main([*args, "validate", str(out)]) == 0
    assert "valid bevbuild-inputs/1 inputs" in capsys.readouterr().out
    group = zarr.open_group(str(out), mode="r+")
    group["sample_id"][0] = group["sample_id"][1]
    assert main([*args, "validate", str(out)]) == 2
    err = capsys.readouterr().err
    assert "array 'sample_id' holds repeated or negative ids" in err
    assert "invalid bevbuild-inputs/1 inputs (1 problem(s))" in err
