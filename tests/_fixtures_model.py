"""Fixtures of the model/train tests: synthetic street scenes as per-cell class counts, an
in-memory dataset shaped like `bevbuild.model.data.BevDataset`, and `bevbuild-bev/1` stores.

A scene: the ego drives up a road through the centre of the grid (heading up). The road has
a dashed centre marking and sidewalks; the blocks beside it are buildings, vegetation or
terrain; ahead, at a random distance, a cross street (an intersection) or nothing. x*
(future) observes every cell within a radius of the driven path from the bottom of the grid
to well past the centre, x (present) only of the path up to the centre, so what lies ahead
(whether and where the cross street is) is for a model to predict.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

# CARLA rows of the classes a scene uses.
MODEL_ROAD, MODEL_SIDEWALK, MODEL_BUILDING, MODEL_VEGETATION = 1, 2, 3, 9
MODEL_TERRAIN, MODEL_MARKING = 10, 24


def model_scene_labels(grid: int, rng: np.random.Generator) -> np.ndarray:
    """(grid, grid) int class labels of one scene (row 0 = far front)."""
    ii, jj = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    fwd = (grid / 2 - ii - 0.5) / grid  # +x forward, in grid units
    left = (grid / 2 - jj - 0.5) / grid  # +y left
    road_half = rng.uniform(0.06, 0.09)
    walk = rng.uniform(0.03, 0.05)
    lateral = left - rng.uniform(-0.03, 0.03) - rng.uniform(-0.15, 0.15) * np.maximum(fwd, 0) ** 2
    dist = np.abs(lateral)
    if rng.random() < 0.6:  # a cross street ahead
        at = rng.uniform(0.1, 0.4)
        dist = np.minimum(dist, np.abs(fwd - at))
    block_kind = rng.choice([MODEL_BUILDING, MODEL_VEGETATION, MODEL_TERRAIN], size=2)
    label = np.where(lateral > 0, block_kind[0], block_kind[1])
    label = np.where(dist < road_half + walk, MODEL_SIDEWALK, label)
    label = np.where(dist < road_half, MODEL_ROAD, label)
    dashes = (np.abs(lateral) < 0.6 / grid) & (np.floor(fwd * grid / 3) % 2 == 0)
    return np.where(dashes & (label == MODEL_ROAD), MODEL_MARKING, label)


def model_scene_counts(
    n: int, grid: int, num_classes: int = 29, *, seed: int = 0, radius: float = 0.22
) -> tuple[np.ndarray, np.ndarray]:
    """(present, future) (n, grid, grid, C) uint16 class counts of `n` scenes."""
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    fwd = (grid / 2 - ii - 0.5) / grid
    left = (grid / 2 - jj - 0.5) / grid
    present = np.zeros((n, grid, grid, num_classes), np.uint16)
    future = np.zeros_like(present)
    for k in range(n):
        label = model_scene_labels(grid, rng)
        reach = rng.uniform(0.15, 0.35)  # how far past the centre x* saw
        # Distance to the driven segment from the bottom to the present (x) or beyond (x*).
        near_past = np.hypot(left, np.maximum(fwd, 0)) < radius
        near_future = np.hypot(left, np.maximum(fwd - reach, 0)) < radius
        near_future |= near_past
        points = rng.integers(1, 8, size=(grid, grid)).astype(np.uint16)
        for mask, out in ((near_future, future[k]), (near_past, present[k])):
            cells = np.flatnonzero(mask & (rng.random((grid, grid)) > 0.05))
            out.reshape(-1, num_classes)[cells, label.reshape(-1)[cells]] = points.reshape(-1)[
                cells
            ]
    return present, future


def model_scaled(counts: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(N, C, H, W) float32 counts / |counts @ E| per cell (BevDataset's counts mode)."""
    c = counts.astype(np.float32)
    norm = np.linalg.norm(c @ table, axis=-1, keepdims=True)
    s = np.divide(c, norm, out=np.zeros_like(c), where=norm > 0)
    return np.ascontiguousarray(s.transpose(0, 3, 1, 2))


class ModelPairs(torch.utils.data.Dataset):
    """In memory, with BevDataset's interface: items (present, future) float32 tensors in
    counts mode (C, H, W) or dense mode (D, H, W)."""

    def __init__(self, present, future, table, mode: str = "counts"):
        self.embedding_table = torch.as_tensor(table, dtype=torch.float32)
        p = torch.from_numpy(model_scaled(present, table))
        f = torch.from_numpy(model_scaled(future, table))
        if mode == "dense":
            p = torch.einsum("nchw,cd->ndhw", p, self.embedding_table)
            f = torch.einsum("nchw,cd->ndhw", f, self.embedding_table)
        self.present, self.future = p, f
        self.mode = mode
        self.dim = int(table.shape[1])
        self.num_classes = int(table.shape[0])
        self.grid_size = int(present.shape[1])
        self.attrs = {"format": "bevbuild-bev/1", "mode": "counts", "recipe_hash": "fixture"}

    def __len__(self) -> int:
        return len(self.present)

    def __getitem__(self, i):
        return self.present[i], self.future[i]


def model_table(dim: int = 384) -> np.ndarray:
    """The CARLA class-embedding table (shipped MiniLM, D = 384), or a random one of `dim`."""
    if dim == 384:
        from bevbuild.taxonomy import Taxonomy

        return Taxonomy.load("carla").embedding_table.astype(np.float32)
    v = np.random.default_rng(7).normal(size=(29, dim)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def model_pairs(n: int = 8, grid: int = 16, *, seed: int = 0, mode: str = "counts", dim=384):
    p, f = model_scene_counts(n, grid, seed=seed)
    return ModelPairs(p, f, model_table(dim), mode)


def model_write_dataset(
    path: Path,
    present: np.ndarray,
    future: np.ndarray,
    table: np.ndarray,
    *,
    split: str = "train",
    resolution_m: float = 0.5,
    recipe_hash: str = "fixture",
) -> Path:
    """A `bevbuild-bev/1` counts store with embedding table `table` (the CARLA h* or a random
    one of another D), written by bevbuild's dataset writer (see `bench_write_dataset`)."""
    from _fixtures_bench import bench_write_dataset

    return bench_write_dataset(
        path,
        present,
        future,
        split=split,
        embedding_table=table,
        resolution_m=resolution_m,
        recipe_hash=recipe_hash,
    )


def model_recipe(**sections):
    """A recipe training the `tiny` model on a `train` split."""
    from bevbuild.recipe import parse_recipe

    data = {
        "name": "model-test",
        "seed": 3,
        "splits": {"train": ["train-seq"]},
        "model": {"name": "hvae", "config": "tiny"},
        "train": {"steps": 6, "batch_size": 2, "checkpoint_every": 3},
    }
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return parse_recipe(data, "<model-test>")


def model_make_workspace(root: Path, *, n: int = 8, grid: int = 16, dim: int = 384, seed=0):
    """A workspace with bev/train.zarr of `n` synthetic scenes."""
    from bevbuild.workspace import Workspace

    ws = Workspace(root)
    p, f = model_scene_counts(n, grid, seed=seed)
    model_write_dataset(ws.dataset("train"), p, f, model_table(dim))
    return ws


@pytest.fixture(scope="session")
def model_workspace(tmp_path_factory):
    """A shared read-only workspace with a 16x16 train split (tests copy it to write)."""
    return model_make_workspace(tmp_path_factory.mktemp("model-ws"))


@pytest.fixture
def model_one_thread():
    """One torch thread for the tiny models of these tests: on a loaded 2-core machine two
    OpenMP threads wait on each other (measured 8x slower per tiny step), and a tiny model
    gains nothing from a second one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
