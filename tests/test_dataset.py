"""The `bevbuild-bev/1` store: writer, reader, the torch Dataset against direct computations,
and `validate_dataset` on valid and corrupted stores."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from bevbuild.dataset import (
    MapWriter,
    create_store,
    open_dataset,
    validate_dataset,
    write_sample_arrays,
)
from bevbuild.errors import BevbuildError
from bevbuild.model.data import BevDataset
from bevbuild.taxonomy import Taxonomy

GRID = 16


def _attrs(split="eval", **extra):
    tax = Taxonomy.load("carla")
    return {
        "resolution_m": 0.5,
        "taxonomy": "carla",
        "class_names": tax.names,
        "embedding_model": tax.embedding_model,
        "dim": tax.dim,
        "split": split,
        "sequences": ["s0", "s1"],
        "recipe": {"name": "t"},
        "recipe_hash": "0" * 16,
        "version": "0.1.0",
        **extra,
    }


def _random_pair(rng, n_classes=29):
    """x counts on a disc, x* = x plus more points on a larger disc."""
    ii, jj = np.meshgrid(np.arange(GRID), np.arange(GRID), indexing="ij")
    r = np.hypot(ii - GRID / 2 + 0.5, jj - GRID / 2 + 0.5)
    present = np.zeros((GRID, GRID, n_classes), np.uint16)
    future = np.zeros_like(present)
    for cls in rng.choice(n_classes, 4, replace=False):
        present[..., cls] = rng.integers(0, 5, (GRID, GRID)) * (r < 5)
        future[..., cls] = present[..., cls] + rng.integers(0, 4, (GRID, GRID)) * (r < 7.5)
    return present, future


def make_store(path, n=6, split="eval", seed=0, augmented=False):
    rng = np.random.default_rng(seed)
    tax = Taxonomy.load("carla")
    create_store(
        path,
        n=n,
        grid=GRID,
        mode="counts",
        embedding_table=tax.embedding_table,
        attrs=_attrs(split),
    )
    writer = MapWriter(path)
    pairs = [_random_pair(rng) for _ in range(n)]
    for i, (p, f) in enumerate(pairs):
        writer.write(i, p[None], f[None])
    aug = np.tile([0, 0, 0, 1, 0, 0], (n, 1)).astype(np.float32)
    copy = np.zeros(n, np.int16)
    if augmented:
        aug[1::2] = [0.3, 1.0, -2.0, 1.1, 0.5, -0.5]
        copy[1::2] = 1
    write_sample_arrays(
        path,
        {
            "sequence_index": np.arange(n) % 2,
            "frame": np.arange(n) * 10,
            "pose": np.tile(np.eye(4), (n, 1, 1)),
            "augmentation": aug,
            "copy": copy,
        },
    )
    return pairs


@pytest.fixture
def store_path(tmp_path):
    path = tmp_path / "eval.zarr"
    pairs = make_store(path)
    return path, pairs


def _normalise(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def test_round_trip_and_attributes(store_path):
    path, pairs = store_path
    store = open_dataset(path)
    assert len(store) == 6 and store.attrs["format"] == "bevbuild-bev/1"
    assert store.attrs["mode"] == "counts" and store.grid_size == GRID
    for i, (p, f) in enumerate(pairs):
        got_p, got_f = store.counts(i)
        np.testing.assert_array_equal(got_p, p)
        np.testing.assert_array_equal(got_f, f)
    info = store.sample_info(3)
    assert info["sequence"] == "s1" and info["frame"] == 30 and info["copy"] == 0
    assert store.group["present"].chunks == (1, GRID, GRID, 29)
    assert validate_dataset(path) == []


def test_the_format_imports_no_torch(store_path):
    """`bevbuild-bev/1` is a file format: opening, reading and validating a store need no
    torch (the torch Dataset is `bevbuild.model.data.BevDataset`)."""
    path, _ = store_path
    code = (
        "import sys; from bevbuild.dataset import open_dataset, validate_dataset; "
        f"store = open_dataset({str(path)!r}); store.embeddings(0); "
        f"assert validate_dataset({str(path)!r}) == []; print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_dense_items_are_normalised_mean_of_class_embeddings(store_path):
    path, pairs = store_path
    ds = BevDataset(path)
    table = Taxonomy.load("carla").embedding_table.astype(np.float64)
    assert ds.dim == 384 and ds.num_classes == 29 and ds.grid_size == GRID and ds.mode == "dense"
    for i, (p, f) in enumerate(pairs):
        x, x_star = ds[i]
        assert x.dtype == torch.float32 and x.shape == (384, GRID, GRID)
        for got, counts in ((x, p), (x_star, f)):
            # independent: the mean of the points' h*, one row per point, normalised
            want = np.zeros((GRID, GRID, 384))
            for a, b, c in zip(*np.nonzero(counts), strict=True):
                want[a, b] += counts[a, b, c] * table[c]
            np.testing.assert_allclose(got.numpy().transpose(1, 2, 0), _normalise(want), atol=1e-5)
            observed = counts.sum(-1) > 0
            assert torch.all((got.norm(dim=0) > 0.999) == torch.from_numpy(observed))


def test_counts_mode_composes_with_the_table_to_the_dense_map(store_path):
    path, _ = store_path
    dense, counts = BevDataset(path, mode="dense"), BevDataset(path, mode="counts")
    assert counts.num_classes == 29
    for i in range(len(dense)):
        for d, c in zip(dense[i], counts[i], strict=True):
            assert c.shape == (29, GRID, GRID)
            composed = torch.einsum("chw,cd->dhw", c, counts.embedding_table)
            torch.testing.assert_close(composed, d, atol=1e-6, rtol=0)


def test_downsampling_sums_blocks_before_normalising(store_path):
    path, pairs = store_path
    ds = BevDataset(path, downsample=4)
    assert ds.grid_size == GRID // 4
    table = Taxonomy.load("carla").embedding_table.astype(np.float64)
    p, _ = pairs[2]
    block = np.zeros((4, 4, 29))
    for a in range(GRID):
        for b in range(GRID):
            block[a // 4, b // 4] += p[a, b]
    np.testing.assert_allclose(
        ds[2][0].numpy().transpose(1, 2, 0), _normalise(block @ table), atol=1e-5
    )
    with pytest.raises(BevbuildError, match="does not divide"):
        BevDataset(path, downsample=3)


def test_dataset_pickles_and_loads_in_workers(store_path):
    path, _ = store_path
    ds = BevDataset(path, mode="counts", downsample=2)
    ds[0]  # opens the store in this process
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[5][1], ds[5][1])
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=1)
    batches = list(loader)
    assert len(batches) == 2 and batches[0][0].shape == (3, 29, GRID // 2, GRID // 2)
    torch.testing.assert_close(batches[1][1][2], ds[5][1])


def test_open_dataset_rejects_missing_and_foreign(tmp_path):
    with pytest.raises(BevbuildError, match="run `bevbuild accumulate`"):
        open_dataset(tmp_path / "none.zarr")
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(BevbuildError, match="no zarr.json"):
        open_dataset(tmp_path / "empty.zarr")
    import zarr

    zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=3).attrs["format"] = "x"
    with pytest.raises(BevbuildError, match="format"):
        open_dataset(tmp_path / "other.zarr")


def _corrupt(path, how):
    import zarr

    g = zarr.open_group(str(path), mode="r+")
    if how == "format":
        g.attrs["format"] = "bevbuild-bev/0"
    elif how == "attr":
        del g.attrs["recipe_hash"]
    elif how == "array":
        del g["copy"]
    elif how == "lost_cell":
        f = np.asarray(g["future"][1])
        p = np.asarray(g["present"][1])
        f[p.sum(-1) > 0] = 0
        g["future"][1] = f
    elif how == "table":
        t = np.asarray(g["embedding_table"][...])
        t[3] *= 2
        g["embedding_table"][...] = t
    elif how == "augmented_eval":
        a = np.asarray(g["augmentation"][...])
        a[2] = [0.1, 0, 0, 1, 0, 0]
        g["augmentation"][...] = a
    elif how == "sequence":
        g["sequence_index"][0] = 7
    elif how == "classes":
        g.attrs["class_names"] = g.attrs["class_names"][:-1]


@pytest.mark.parametrize(
    "how, message",
    [
        ("format", "format attribute"),
        ("attr", "missing attribute 'recipe_hash'"),
        ("array", "missing array 'copy'"),
        ("lost_cell", "sample 1: "),
        ("table", "not unit vectors"),
        ("augmented_eval", "augmented"),
        ("sequence", "sequence_index outside"),
        ("classes", "embedding_table is float32 (29, 384)"),
    ],
)
def test_validate_reports_each_corruption(tmp_path, how, message):
    path = tmp_path / "eval.zarr"
    make_store(path)
    _corrupt(path, how)
    problems = validate_dataset(path)
    assert problems and any(message in p for p in problems), problems


def test_train_split_may_hold_augmented_copies(tmp_path):
    path = tmp_path / "train.zarr"
    make_store(path, split="train", augmented=True)
    assert validate_dataset(path) == []
    import zarr

    g = zarr.open_group(str(path), mode="r+")
    copy = np.asarray(g["copy"][...])
    copy[1] = 0
    g["copy"][...] = copy
    assert any("original samples (copy 0) are augmented" in p for p in validate_dataset(path))


def test_cli_validate_dataset(store_path, capsys):
    from bevbuild.cli import main

    path, _ = store_path
    assert main(["validate", str(path)]) == 0
    assert "valid bevbuild-bev/1 dataset" in capsys.readouterr().out
    _corrupt(path, "lost_cell")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "unobserved in x*" in err and "invalid bevbuild-bev/1 dataset" in err


def test_dense_store_round_trip(tmp_path):
    tax = Taxonomy.load("carla")
    path = tmp_path / "ov.zarr"
    create_store(
        path, n=2, grid=GRID, mode="dense", embedding_table=tax.embedding_table, attrs=_attrs()
    )
    rng = np.random.default_rng(1)
    present = np.zeros((2, GRID, GRID, 384), np.float16)
    present[:, 4:9, 3:7] = _normalise(rng.normal(size=(2, 5, 4, 384))).astype(np.float16)
    future = present.copy()
    future[:, 10:12] = _normalise(rng.normal(size=(2, 2, GRID, 384))).astype(np.float16)
    MapWriter(path).write(0, present, future)
    write_sample_arrays(
        path,
        {
            "sequence_index": [0, 1],
            "frame": [0, 1],
            "pose": np.tile(np.eye(4), (2, 1, 1)),
            "augmentation": np.tile([0, 0, 0, 1, 0, 0], (2, 1)),
            "copy": [0, 0],
        },
    )
    assert validate_dataset(path) == []
    ds = BevDataset(path)
    x, x_star = ds[1]
    np.testing.assert_allclose(
        x.numpy().transpose(1, 2, 0), _normalise(present[1].astype(np.float32)), atol=1e-6
    )
    assert torch.count_nonzero(x_star.norm(dim=0) > 0) == 5 * 4 + 2 * GRID
    with pytest.raises(BevbuildError, match="counts mode needs a counts dataset"):
        BevDataset(path, mode="counts")
    with pytest.raises(BevbuildError, match="no class counts"):
        open_dataset(path).counts(0)
