"""Recipe bounds: non-finite or unbounded values, a grid that cannot fit in memory, a sequence
twice in a split and an empty split are one-line errors naming the key; nothing is left under
bev/ (no `.partial`)."""

from __future__ import annotations

import pytest
from fixtures.accumulate import acc_recipe_dict, acc_write_recipe
from fixtures.inputs import inputs_workspace

from bevbuild.accumulate.inputs import check_fits, task_bytes
from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.recipe import load_recipe


def _one_line(capsys, rc) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


@pytest.mark.parametrize(
    "change, key, message",
    [
        ({"accumulate": {"resolution_m": float("inf")}}, "accumulate.resolution_m", "finite"),
        ({"accumulate": {"past_horizon_m": float("nan")}}, "accumulate.past_horizon_m", "finite"),
        ({"accumulate": {"grid_size": 100_000}}, "accumulate.grid_size", "less than or equal"),
        ({"accumulate": {"resolution_m": 1e9}}, "accumulate.resolution_m", "less than or equal"),
        ({"splits": {"eval": ["a", "b", "a"]}}, "splits", "split 'eval' lists sequence 'a' twice"),
        ({"splits": {"train": ["a"], "eval": []}}, "splits", "split 'eval' lists no sequence"),
        ({"splits": {"train": ["a"], "eval": ["a"]}}, "splits", "'a' is in both"),
        ({"splits": {"eval": ["../../etc"]}}, "splits", "'../../etc', not a folder name"),
        ({"splits": {"../../x": ["a"]}}, "splits", "split '../../x' is not a folder name"),
        ({"model": {"name": ".."}}, "model.name", "should match pattern"),
    ],
)
def test_recipe_bounds_are_one_line_naming_the_key(tmp_path, capsys, change, key, message):
    data = acc_recipe_dict()
    for section, value in change.items():
        if section == "splits" or section not in data:
            data[section] = value
        else:
            data[section].update(value)
    path = acc_write_recipe(tmp_path / "r.toml", data)
    with pytest.raises(BevbuildError) as exc:
        load_recipe(path)
    assert f"key '{key}'" in str(exc.value) and message in str(exc.value), str(exc.value)
    line = _one_line(capsys, main(["-w", str(tmp_path / "ws"), "-p", str(path), "accumulate"]))
    assert line.startswith(f"error: {path}: key '{key}'") and message in line
    assert not (tmp_path / "ws" / "bev").exists()


def test_a_grid_beyond_memory_is_refused_before_any_work(inputs_log, tmp_path, capsys):
    # 30000 x 30000 cells x 29 classes: hundreds of GB per sample; refused from the estimate
    ws, _, recipe = inputs_workspace(tmp_path, inputs_log, grid_size=30_000)
    line = _one_line(capsys, main(["-w", str(ws), "-p", str(recipe), "accumulate"]))
    assert line.startswith(f"error: {recipe}: key 'accumulate.grid_size': 30000x30000 cells")
    assert "GB" in line and "available" in line
    assert not (ws / "bev" / ".partial").exists() and not (ws / "bev" / "eval.zarr").exists()


def test_memory_estimate_counts_both_maps_of_every_copy():
    # x and x* of each copy as uint16, plus one copy's uint32 working counts (3 arrays)
    cells = 128 * 128 * 29
    assert task_bytes(128, 29, 5, "counts") == 2 * 5 * cells * 2 + 3 * cells * 4
    need = check_fits(128, 29, 5, "counts", 2, "r.toml", available=10**12)
    assert need == 2 * task_bytes(128, 29, 5, "counts")
    with pytest.raises(BevbuildError, match="key 'accumulate.grid_size'.*2 worker"):
        check_fits(128, 29, 5, "counts", 2, "r.toml", available=need - 1)
