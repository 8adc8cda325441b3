"""The public Python API (docs/api.md): the page's examples run as written; the reader and the
torch Dataset against the raw zarr arrays; `evaluate` on an object equals `bevbuild benchmark`
on the same predictor named by a spec; the metric class equals the benchmark's numbers."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from fixtures.bench import bench_copy_workspace, bench_make_workspace, bench_recipe
from torch.utils.data import DataLoader

import bevbuild
from bevbuild.cli import main
from bevbuild.metrics import best_of_n_values
from bevbuild.thresholds import fit_thresholds

ROOT = Path(__file__).resolve().parents[1]

BLUR_MODULE = """
import torch
import torch.nn.functional as F


class Blur:
    def sample(self, x, n):
        observed = (x != 0).any(dim=1, keepdim=True)
        draws = []
        for k in range(n):
            size = 2 * k + 3
            blurred = F.avg_pool2d(x, size, stride=1, padding=size // 2)
            draws.append(torch.where(observed, x, blurred))
        return torch.stack(draws, dim=1)
"""


@pytest.fixture(scope="module")
def api_ws(tmp_path_factory):
    """A workspace with train/urban datasets and fitted thresholds (tests must not write)."""
    ws = bench_make_workspace(tmp_path_factory.mktemp("api"), train=12, evaluation=5, grid=16)
    fit_thresholds(ws, bench_recipe(), progress=False)
    return ws


@pytest.fixture
def blur_module(tmp_path, monkeypatch):
    folder = tmp_path / "thirdparty"
    folder.mkdir()
    (folder / "blurmod.py").write_text(BLUR_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    import importlib

    return importlib.import_module("blurmod")


def _recipe_file(tmp_path: Path, **benchmark) -> str:
    bench_recipe(benchmark={"samples": 4, "figures": 1, **benchmark}).write_resolved(tmp_path)
    return str(tmp_path / "recipe.toml")


def _without_timings(results: dict) -> dict:
    """results.json less what a clock measures (sampling latency)."""
    out = json.loads(json.dumps(results))
    for split in out["splits"].values():
        for method in split["methods"].values():
            method.pop("latency", None)
            method.pop("seconds_per_sample", None)
    return out


def _dataset_with_copies(path: Path) -> Path:
    """A counts store of 6 samples, each original followed by one augmented copy."""
    from fixtures.bench import bench_scene_counts

    from bevbuild.dataset import MapWriter, create_store, write_sample_arrays
    from bevbuild.taxonomy import Taxonomy

    tax = Taxonomy.load("carla")
    p, f = bench_scene_counts(6, 8, seed=3)
    attrs = {"resolution_m": 1.0, "taxonomy": "carla", "class_names": tax.names}
    attrs |= {"embedding_model": tax.embedding_model, "dim": tax.embedding_table.shape[1]}
    attrs |= {"split": "train", "sequences": ["s0", "s1"], "recipe": {}, "recipe_hash": "x"}
    create_store(path, n=6, grid=8, mode="counts", embedding_table=tax.embedding_table, attrs=attrs)
    MapWriter(path).write(0, p, f)
    aug = np.tile(np.array([0, 0, 0, 1, 0, 0], np.float32), (6, 1))
    aug[1::2, 0] = 0.5
    write_sample_arrays(
        path,
        {
            "sequence_index": np.array([0, 0, 0, 0, 1, 1]),
            "frame": np.array([10, 10, 20, 20, 5, 5]),
            "pose": np.tile(np.eye(4), (6, 1, 1)) + np.arange(6)[:, None, None] * 0,
            "augmentation": aug,
            "copy": np.array([0, 1, 0, 1, 0, 1]),
        },
    )
    return path


def _mark_seen(item: dict) -> dict:
    """A transform a spawned DataLoader worker can import."""
    return {**item, "seen": 1}


# ---- docs/api.md, verbatim -----------------------------------------------------------------


def test_the_api_page_runs_as_written(api_ws, tmp_path, monkeypatch):
    doc = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    assert len(blocks) >= 4
    bench_copy_workspace(api_ws, tmp_path / "workspace")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__api_doc__"}
    for block in blocks:
        exec(compile(textwrap.dedent(block), "docs/api.md", "exec"), namespace)
    saved = json.loads((tmp_path / "reports" / "blur" / "results.json").read_text())
    assert saved == namespace["results"].to_dict()
    assert (tmp_path / "reports" / "blur" / "table.md").read_text() == namespace["results"].table()
    # the page scores, it does not write into the workspace
    assert not (tmp_path / "workspace" / "reports").exists()


def test_import_bevbuild_loads_no_heavy_module():
    heavy = "('torch', 'numpy', 'zarr')"
    code = f"import sys, bevbuild; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert callable(bevbuild.evaluate) and "TorchDataset" in dir(bevbuild)
    with pytest.raises(AttributeError):
        bevbuild.no_such_name  # noqa: B018


# ---- reading ------------------------------------------------------------------------------


def test_open_dataset_reads_records_as_stored(api_ws):
    path = api_ws.dataset("urban")
    ds = bevbuild.open_dataset(path)
    g = zarr.open_group(str(path), mode="r")
    assert len(ds) == g["present"].shape[0] == 5
    assert ds.grid_size == 16 and ds.resolution_m == 0.5 and ds.split == "urban"
    assert ds.class_names == list(g.attrs["class_names"]) and ds.dim == g.attrs["dim"]
    np.testing.assert_array_equal(ds.embedding_table, g["embedding_table"][:])
    for i in range(len(ds)):
        s = ds[i]
        np.testing.assert_array_equal(s.present, g["present"][i])
        np.testing.assert_array_equal(s.future, g["future"][i])
        # the masks from the cell embeddings, as docs/metrics.md defines them
        table = g["embedding_table"][:].astype(np.float64)
        norm_xs = np.linalg.norm(g["future"][i].astype(np.float64) @ table, axis=-1)
        norm_x = np.linalg.norm(g["present"][i].astype(np.float64) @ table, axis=-1)
        np.testing.assert_array_equal(s.mask_all, norm_xs > 0)
        np.testing.assert_array_equal(s.mask_unobs, (norm_xs > 0) & ~(norm_x > 0))
        assert s.mask_unobs.any() and s.index == i and s.original
        assert s.sequence == "urban-seq" and s.frame == i
    assert ds[-1].index == 4
    with pytest.raises(IndexError):
        ds[5]


def test_records_name_their_copies_and_originals(tmp_path):
    ds = bevbuild.open_dataset(_dataset_with_copies(tmp_path / "t.zarr"))
    assert ds.originals().tolist() == [0, 2, 4]
    assert [ds[i].original for i in range(6)] == [True, False] * 3
    assert [ds[i].sequence for i in range(6)] == ["s0"] * 4 + ["s1"] * 2
    assert ds[3].frame == 20 and ds[3].copy == 1 and ds[3].augmentation[0] == 0.5


def test_a_missing_dataset_is_a_one_line_error(tmp_path):
    with pytest.raises(bevbuild.BevbuildError, match="no such dataset"):
        bevbuild.open_dataset(tmp_path / "nothing.zarr")


# ---- the torch Dataset --------------------------------------------------------------------


def test_torch_dataset_items_equal_the_records(api_ws):
    from bevbuild.model.data import BevDataset

    path = api_ws.dataset("urban")
    ds, reader = bevbuild.TorchDataset(path, downsample=2), bevbuild.open_dataset(path)
    model_maps = BevDataset(path, downsample=2)
    for k in range(len(ds)):
        item, s = ds[k], reader[k]
        # x* pooled 2x2 and normalised, independently in float64
        pooled = s.future.astype(np.float64).reshape(8, 2, 8, 2, -1).sum(axis=(1, 3))
        dense = pooled @ reader.embedding_table.astype(np.float64)
        norm = np.linalg.norm(dense, axis=-1, keepdims=True)
        want = np.divide(dense, norm, out=np.zeros_like(dense), where=norm > 0)
        np.testing.assert_allclose(item["future"].numpy(), want.transpose(2, 0, 1), atol=1e-6)
        seen = s.mask_all.reshape(8, 2, 8, 2).any(axis=(1, 3))
        seen_x = s.present.reshape(8, 2, 8, 2, -1).any(axis=(1, 3, 4))
        np.testing.assert_array_equal(item["mask_all"].numpy(), seen)
        np.testing.assert_array_equal(item["mask_unobs"].numpy(), seen & ~seen_x)
        assert item["present"].shape == (reader.dim, 8, 8)
        assert torch.equal(item["present"], model_maps[k][0])
        assert int(item["index"]) == k and item["sequence"] == "urban-seq"
        assert item["pose"].dtype == torch.float64 and bool(item["original"])


def test_originals_only_transform_and_loader_workers(tmp_path):
    path = _dataset_with_copies(tmp_path / "t.zarr")
    ds = bevbuild.TorchDataset(path, mode="counts", originals_only=True, transform=_mark_seen)
    assert len(ds) == 3
    assert [int(ds[k]["index"]) for k in range(3)] == [0, 2, 4]
    assert all(ds[k]["seen"] == 1 for k in range(3))
    assert ds[0]["present"].shape == (29, 8, 8)  # counts mode: C channels
    alone = [ds[k] for k in range(3)]
    loader = DataLoader(ds, batch_size=2, num_workers=2, multiprocessing_context="spawn")
    batches = list(loader)
    assert batches[0]["index"].tolist() == [0, 2] and batches[1]["index"].tolist() == [4]
    assert batches[0]["sequence"] == ["s0", "s0"]
    got = torch.cat([b["future"] for b in batches])
    assert torch.equal(got, torch.stack([a["future"] for a in alone]))


# ---- evaluate -----------------------------------------------------------------------------


def test_evaluate_on_an_object_equals_the_cli(api_ws, tmp_path, blur_module):
    ws = bench_copy_workspace(api_ws, tmp_path / "ws")
    recipe = _recipe_file(tmp_path)
    assert main(["-w", str(ws.root), "-p", recipe, "benchmark", "--predictor", "blurmod:Blur"]) == 0
    cli = json.loads((ws.report("blurmod-Blur") / "results.json").read_text())
    results = bevbuild.evaluate(blur_module.Blur(), ws.root, pipeline=recipe, name="blurmod:Blur")
    assert _without_timings(results.to_dict()) == _without_timings(cli)
    blur = cli["splits"]["urban"]["methods"]["blurmod:Blur"]
    assert results.miou("urban") == blur["miou"]["all"][0]
    # a class is called as `module:attr` would be, and the default name is the class's
    by_class = bevbuild.evaluate(blur_module.Blur, ws.root, pipeline=recipe)
    assert by_class.model == "Blur"
    got = by_class.to_dict()["splits"]["urban"]["methods"]["Blur"]
    assert got["miou"] == blur["miou"]
    assert sorted(p.name for p in (ws.root / "reports").iterdir()) == ["blurmod-Blur"]


def test_evaluate_splits_and_errors(api_ws, tmp_path, blur_module):
    recipe = bench_recipe(splits={"train": ["t"], "urban": ["u"], "highway": ["h"]})
    with pytest.raises(bevbuild.BevbuildError, match="no dataset for split 'highway'"):
        bevbuild.evaluate(blur_module.Blur(), api_ws.root, pipeline=recipe, samples=2)
    with pytest.raises(bevbuild.BevbuildError, match="'rural' is not an evaluation split"):
        bevbuild.evaluate(
            blur_module.Blur(), api_ws.root, pipeline=bench_recipe(), splits=["rural"]
        )
    with pytest.raises(bevbuild.BevbuildError, match="no sample"):
        bevbuild.evaluate(object(), api_ws.root, pipeline=bench_recipe())


def test_results_save_load_and_table(api_ws, tmp_path):
    from bevbuild.benchmark import markdown_table

    results = bevbuild.evaluate("nearest", api_ws.root, pipeline=bench_recipe(), samples=2)
    out = results.save(tmp_path / "r")
    assert json.loads((out / "results.json").read_text()) == results.to_dict()
    assert (out / "table.md").read_text() == markdown_table(results.to_dict()) == results.table()
    again = bevbuild.Results.load(out)
    assert again.to_dict() == results.to_dict() and again.splits == ["urban"]
    nearest = results.to_dict()["splits"]["urban"]["methods"]["nearest"]["miou"]["unobs"][0]
    assert results.miou("urban", mask="unobs") == nearest
    with pytest.raises(KeyError, match="n = 3"):
        results.miou("urban", n=3)


# ---- the metric ---------------------------------------------------------------------------


def test_the_metric_class_equals_the_benchmark(api_ws, blur_module):
    """BestOfNMIoU over the split's samples, fed the predictor's draws, gives the numbers of
    `evaluate` (which are the CLI's), for a sampling predictor (best of 4) and a
    deterministic baseline (one draw)."""
    from bevbuild.baselines import Nearest

    recipe = bench_recipe()
    results = bevbuild.evaluate(blur_module.Blur(), api_ws.root, pipeline=recipe, samples=4)
    methods = results.to_dict()["splits"]["urban"]["methods"]
    loader = DataLoader(bevbuild.TorchDataset(api_ws.dataset("urban")), batch_size=2)
    for name, predictor, n in (("Blur", blur_module.Blur(), 4), ("nearest", Nearest(), 1)):
        metric = bevbuild.BestOfNMIoU.from_workspace(
            api_ws.root, pipeline=recipe, n_values=best_of_n_values(4)
        )
        for batch in loader:
            draws = predictor.sample(batch["present"], n)
            metric.update(draws, batch["present"], batch["future"])
        named = metric.compute_named()
        assert named["miou"] == methods[name]["miou"], name
        assert named["iou"] == {q: methods[name]["iou"][q] for q in metric.queries}, name
        metric.reset()
        assert len(metric._iou.counts("all")[0]) == 0


def test_the_metric_at_n_1_is_torchmetrics_jaccard(api_ws):
    """One draw: the pooled IoU of a query is torchmetrics' BinaryJaccardIndex over the mask's
    cells of every sample at once (masks from the records, independently of the metric's)."""
    from torchmetrics.classification import BinaryJaccardIndex

    metric = bevbuild.BestOfNMIoU.from_workspace(api_ws.root, pipeline=bench_recipe())
    ds = bevbuild.TorchDataset(api_ws.dataset("urban"))
    torch.manual_seed(1)
    items = [ds[k] for k in range(len(ds))]
    noisy = [it["future"] + 0.025 * torch.randn_like(it["future"]) for it in items]
    for it, draw in zip(items, noisy, strict=True):
        metric.update(draw[None, None], it["present"][None], it["future"][None])
    got = metric.compute()["iou"]
    for mask in ("all", "unobs"):
        assert 0.1 < float(got[mask].min()) and float(got[mask].max()) <= 1
        assert float(got[mask].min()) < 0.9  # the noise flips some cells: a real comparison
        for q in range(len(metric.queries)):
            jaccard = BinaryJaccardIndex()
            e, tau = metric.embeddings[q], metric.thresholds[q]
            for it, draw in zip(items, noisy, strict=True):
                m = it[f"mask_{mask}"]
                unit = torch.nn.functional.normalize(draw, dim=0)
                pred = torch.einsum("dhw,d->hw", unit, e) > tau
                target = torch.einsum("dhw,d->hw", it["future"], e) > tau
                jaccard.update(pred[m].long(), target[m].long())
            assert abs(float(jaccard.compute()) - float(got[mask][q, 0])) < 1e-6, (mask, q)
