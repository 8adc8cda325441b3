"""Fixtures of the bad-input tests (tests/test_inputs_*.py): one small ray-cast log to copy and
damage, a recipe accumulating it, and writers that rewrite a log's parquet files the way a
broken exporter would (keeping one row group per frame)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

INPUTS_SEQUENCE = "in-a"


@pytest.fixture(scope="session")
def inputs_log(tmp_path_factory) -> Path:
    """A valid 30-frame log (8 x 128 LiDAR, 1 m a frame, ground-truth poses). Copy, never
    modify: `inputs_workspace(tmp_path, inputs_log)`."""
    from _fixtures_accumulate import acc_make_log

    path = tmp_path_factory.mktemp("inputs-log") / INPUTS_SEQUENCE
    acc_make_log(path, sequence=INPUTS_SEQUENCE, frames=30, step_m=1.0, channels=8, azimuth=128)
    return path


def inputs_workspace(root: Path, log: Path, **accumulate) -> tuple[Path, Path, Path]:
    """(workspace, its copy of the log, recipe file): a workspace at `root`/ws whose one
    evaluation split is the log, and a recipe (gt poses, grid 32 at 1 m) with `accumulate`
    overrides."""
    from _fixtures_accumulate import acc_recipe_dict, acc_write_recipe

    ws = root / "ws"
    copy = ws / "logs" / INPUTS_SEQUENCE
    shutil.copytree(log, copy)
    recipe = acc_recipe_dict(**accumulate)
    recipe["splits"] = {"eval": [INPUTS_SEQUENCE]}
    return ws, copy, acc_write_recipe(root / "recipe.toml", recipe)


def inputs_rewrite_points(log: Path, change, schema: pa.Schema | None = None) -> None:
    """points.parquet through `change(table) -> table`, rewritten one row group per frame."""
    path = log / "points.parquet"
    table = change(pq.read_table(path))
    frames = table.column("frame").to_numpy()
    with pq.ParquetWriter(path, schema or table.schema) as writer:
        for f in np.unique(frames):
            writer.write_table(table.filter(pa.compute.equal(table.column("frame"), f)))


def inputs_rewrite_frames(log: Path, change) -> None:
    """frames.parquet through `change(table) -> table`."""
    path = log / "frames.parquet"
    pq.write_table(change(pq.read_table(path)), path)


def inputs_set_column(table: pa.Table, name: str, values, type_: pa.DataType | None = None):
    """`table` with column `name` replaced by `values` (of its own type unless `type_`)."""
    i = table.schema.get_field_index(name)
    field = table.schema.field(name)
    if type_ is not None:
        field = field.with_type(type_)
    return table.set_column(i, field, pa.array(values, field.type))
