"""Self-describing stores: every array of a dataset (as `accumulate` writes it, counts and
dense), of an inputs store (`export-inputs`) and of a predictions store (written as
docs/benchmarking-your-model.md shows) has dimension names and attributes, so
`xarray.open_zarr` opens each as one Dataset with the zarr arrays' values."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import numpy as np
import pytest
import zarr
from fixtures.bench import bench_make_workspace, bench_recipe, bench_scene_counts
from fixtures.bench import bench_write_dataset as write_bench_dataset

from bevbuild.accumulate import accumulate
from bevbuild.dataset import AUGMENTATION_COLUMNS
from bevbuild.recipe import parse_recipe
from bevbuild.workspace import Workspace

xr = pytest.importorskip("xarray")  # the test extra installs it

ROOT = Path(__file__).resolve().parents[1]


def _assert_opens_as_the_zarr_arrays(path: Path, group: str | None = None) -> object:
    """xarray.open_zarr(path) holds every array of the zarr group, with its values, and
    every array names its dimensions."""
    store = zarr.open_group(str(path if group is None else path / group), mode="r")
    ds = xr.open_zarr(str(path), group=group, consolidated=False)
    arrays = dict(store.arrays())
    assert set(ds.data_vars) | set(ds.coords) == set(arrays)
    for name, arr in arrays.items():
        assert arr.metadata.dimension_names is not None, name
        assert ds[name].dims == tuple(arr.metadata.dimension_names), name
        np.testing.assert_array_equal(ds[name].values, arr[...], err_msg=name)
    return ds


def test_an_accumulated_dataset_opens_in_xarray(acc_workspace, tmp_path):
    root, recipe = acc_workspace
    (tmp_path / "logs").symlink_to(root / "logs")
    accumulate(Workspace(tmp_path), parse_recipe(recipe, "test"), splits=["train"], progress=False)
    path = tmp_path / "bev" / "train.zarr"
    ds = _assert_opens_as_the_zarr_arrays(path)
    g = zarr.open_group(str(path), mode="r")
    n, grid, _, c = g["present"].shape
    assert dict(ds.sizes) == {
        "sample": n,
        "row": grid,
        "col": grid,
        "class": c,
        "dim": g.attrs["dim"],
        "pose_row": 4,
        "pose_col": 4,
        "augmentation_param": 6,
    }
    assert ds["augmentation"].attrs["columns"] == AUGMENTATION_COLUMNS
    assert ds["augmentation"].attrs["column_units"] == ["rad", "m", "m", "1", "m", "m"]
    assert ds["present"].attrs["units"] == "points" and ds["pose"].attrs["units"] == "m"
    assert ds.attrs["format"] == "bevbuild-bev/1" and ds.attrs["split"] == "train"
    assert int((ds["copy"] > 0).sum()) > 0  # the training split's augmented copies


def test_a_dense_dataset_opens_in_xarray(tmp_path):
    p, f = bench_scene_counts(3, 8, seed=2)
    path = write_bench_dataset(tmp_path / "dense.zarr", p, f, split="urban", mode="dense")
    ds = _assert_opens_as_the_zarr_arrays(path)
    assert ds["present_emb"].dims == ("sample", "row", "col", "dim")
    assert ds["present_emb"].attrs["units"] == "1"
    assert ds.sizes["class"] == 29 and ds["embedding_table"].dims == ("class", "dim")


def test_inputs_and_predictions_stores_open_in_xarray(tmp_path, monkeypatch):
    from bevbuild.benchmark.predictors import validate_predictions
    from bevbuild.benchmark.stores import export_inputs
    from bevbuild.thresholds import fit_thresholds

    ws = bench_make_workspace(tmp_path / "ws", train=6, evaluation=3, grid=8)
    recipe = bench_recipe()
    fit_thresholds(ws, recipe, progress=False)
    monkeypatch.chdir(tmp_path)
    export_inputs(ws, recipe, "urban", tmp_path / "urban-inputs.zarr", progress=False)
    inputs = _assert_opens_as_the_zarr_arrays(tmp_path / "urban-inputs.zarr")
    assert inputs["present"].dims == ("sample", "row", "col", "dim")

    # The predictions store exactly as the docs write it, with a model that copies x.
    doc = (ROOT / "docs" / "benchmarking-your-model.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", doc, re.S) if "preds.zarr" in b)

    def my_model(x, n):
        return np.repeat(x[:, None], n, axis=1)

    exec(
        compile(textwrap.dedent(code), "benchmarking-your-model.md", "exec"), {"my_model": my_model}
    )
    preds = _assert_opens_as_the_zarr_arrays(tmp_path / "preds.zarr", group="urban")
    assert preds["draws"].dims == ("sample", "draw", "row", "col", "dim")
    assert preds.sizes["draw"] == 8
    assert validate_predictions(tmp_path / "preds.zarr", ws, recipe) == []
