"""Fixtures of the thresholds/benchmark tests: tiny `bevbuild-bev/1` datasets of synthetic
street scenes, written to the documented zarr layout, and workspaces holding them.

A scene is a straight road through the grid at a random heading and offset: road with a
centre-line marking, sidewalks on both sides, vegetation on one side beyond them and
buildings on the other. x* (future) observes every cell within a large radius of the ego,
x (present) a smaller disc of it with fewer points per cell, so the unobserved ring has
structure a predictor (or the `nearest` baseline) can get right or wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

# CARLA rows of the classes a scene uses.
ROAD, SIDEWALK, BUILDING, VEGETATION, CAR, ROAD_MARKING = 1, 2, 3, 9, 14, 24


def bench_scene_counts(
    n: int,
    grid: int,
    num_classes: int = 29,
    *,
    seed: int = 0,
    present_radius: float = 0.3,
    future_radius: float = 0.48,
) -> tuple[np.ndarray, np.ndarray]:
    """(present, future) per-cell class counts, (n, grid, grid, C) uint16 each."""
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    x = (grid / 2 - ii - 0.5) / grid
    y = (grid / 2 - jj - 0.5) / grid
    r = np.hypot(x, y)
    present = np.zeros((n, grid, grid, num_classes), np.uint16)
    future = np.zeros_like(present)
    for k in range(n):
        theta = rng.uniform(0, np.pi)
        s = x * np.cos(theta) + y * np.sin(theta) - rng.uniform(-0.08, 0.08)
        road_half = rng.uniform(0.07, 0.12)
        walk = rng.uniform(0.03, 0.06)
        label = np.where(s > 0, VEGETATION, BUILDING)
        label = np.where(np.abs(s) < road_half + walk, SIDEWALK, label)
        label = np.where(np.abs(s) < road_half, ROAD, label)
        points = rng.integers(2, 9, size=(grid, grid))
        observed = (r < future_radius) & (rng.random((grid, grid)) > 0.05)
        cells = np.flatnonzero(observed)
        f = future[k].reshape(-1, num_classes)
        f[cells, label.reshape(-1)[cells]] = points.reshape(-1)[cells]
        # The centre line: a marking share in road cells, and a few parked cars.
        line = observed & (np.abs(s) < 0.6 / grid)
        f[np.flatnonzero(line), ROAD_MARKING] = 4
        cars = observed & (label == ROAD) & (rng.random((grid, grid)) < 0.03)
        f[np.flatnonzero(cars), CAR] = 3
        seen = (r < present_radius) & observed
        p = present[k].reshape(-1, num_classes)
        p[np.flatnonzero(seen)] = np.maximum(
            f[np.flatnonzero(seen)] // 2, f[np.flatnonzero(seen)] > 0
        )
    return present, future


def bench_write_dataset(
    path: Path,
    present: np.ndarray,
    future: np.ndarray | None = None,
    *,
    split: str = "train",
    taxonomy=None,
    embedding_table: np.ndarray | None = None,
    resolution_m: float = 0.5,
    mode: str = "counts",
    recipe_hash: str = "fixture",
) -> Path:
    """A `bevbuild-bev/1` store of (n, H, W, C) counts, written by `bevbuild.dataset`'s writer
    (`create_store`, `MapWriter`, `write_sample_arrays`, as `accumulate` writes it) into a
    temporary folder renamed when complete. mode = "dense" stores normalise(counts @ E).
    `embedding_table` defaults to the taxonomy's h* (a stand-in table is attributed to the
    embedding model "random"). One sequence, un-augmented samples at the identity pose."""
    from bevbuild import __version__
    from bevbuild.atomic import atomic_dir
    from bevbuild.dataset import IDENTITY_AUGMENTATION, MapWriter, create_store, write_sample_arrays
    from bevbuild.taxonomy import Taxonomy

    tax = taxonomy or Taxonomy.load("carla")
    table = tax.embedding_table if embedding_table is None else embedding_table
    table = np.asarray(table, np.float32)
    own = table.shape == tax.embedding_table.shape and np.allclose(table, tax.embedding_table)
    future = present if future is None else future
    maps = (present, future)
    if mode == "dense":
        maps = tuple(_unit_embeddings(m, table).astype(np.float16) for m in maps)
    n, grid = present.shape[:2]
    attrs = {
        "resolution_m": resolution_m,
        "taxonomy": tax.name,
        "class_names": tax.names,
        "embedding_model": tax.embedding_model if own else "random",
        "dim": int(table.shape[1]),
        "split": split,
        "sequences": [f"{split}-seq"],
        "recipe": {},
        "recipe_hash": recipe_hash,
        "version": __version__,
    }
    with atomic_dir(path) as tmp:
        create_store(tmp, n=n, grid=grid, mode=mode, embedding_table=table, attrs=attrs)
        MapWriter(tmp).write(0, *maps)
        per = {
            "sequence_index": np.zeros(n),
            "frame": np.arange(n),
            "pose": np.tile(np.eye(4), (n, 1, 1)),
            "augmentation": np.tile(IDENTITY_AUGMENTATION, (n, 1)),
            "copy": np.zeros(n),
        }
        write_sample_arrays(tmp, per)
    return Path(path)


def _unit_embeddings(counts: np.ndarray, table: np.ndarray) -> np.ndarray:
    """normalise(counts @ E) per cell, zero where unobserved."""
    dense = counts.astype(np.float32) @ table
    norm = np.linalg.norm(dense, axis=-1, keepdims=True)
    return np.divide(dense, norm, out=np.zeros_like(dense), where=norm > 0)


def bench_make_workspace(
    root: Path, *, train: int = 24, evaluation: int = 6, grid: int = 32, seed: int = 0
):
    """A workspace with bev/train.zarr and bev/urban.zarr of synthetic scenes."""
    from bevbuild.workspace import Workspace

    ws = Workspace(root)
    ws.bev.mkdir(parents=True, exist_ok=True)
    p, f = bench_scene_counts(train, grid, seed=seed)
    bench_write_dataset(ws.dataset("train"), p, f, split="train")
    p, f = bench_scene_counts(evaluation, grid, seed=seed + 1000)
    bench_write_dataset(ws.dataset("urban"), p, f, split="urban")
    return ws


def bench_recipe(**sections):
    """A recipe with a `train` and an `urban` split (the sequences only name the splits)."""
    from bevbuild.recipe import parse_recipe

    data = {"name": "bench-test", "splits": {"train": ["train-seq"], "urban": ["urban-seq"]}}
    data.update(sections)
    return parse_recipe(data, "<bench-test>")


@pytest.fixture(scope="session")
def bench_workspace(tmp_path_factory):
    """A shared read-only workspace with train/urban datasets (tests must not write to it)."""
    return bench_make_workspace(tmp_path_factory.mktemp("bench-ws"))


def bench_model_recipe(**sections):
    """bench_recipe with the `tiny` model trained a few steps and a short benchmark."""
    data = {
        "model": {"name": "tiny", "config": "tiny"},
        "train": {"steps": 6},
        "benchmark": {"samples": 4, "figures": 2},
    }
    data.update(sections)
    return bench_recipe(**data)


@pytest.fixture(scope="session")
def bench_trained(tmp_path_factory):
    """A workspace after `bevbuild run` of thresholds, train (`tiny`, 6 steps) and benchmark
    on 16x16 synthetic scenes: (ws, recipe, stage results). Tests must not write to it; copy
    it with `bench_copy_workspace`."""
    from bevbuild import runner

    ws = bench_make_workspace(
        tmp_path_factory.mktemp("bench-trained"), train=16, evaluation=3, grid=16
    )
    recipe = bench_model_recipe()
    results = runner.run(ws, recipe, only=["thresholds", "train", "benchmark"], progress=False)
    return ws, recipe, results


def bench_copy_workspace(ws, dest: Path):
    """A copy of a workspace with the files' modification times (so stamps still match)."""
    import shutil

    from bevbuild.workspace import Workspace

    shutil.copytree(ws.root, dest, copy_function=shutil.copy2)
    return Workspace(dest)
