"""`bevbuild train` through the CLI, on `bevbuild-bev/1` stores read by BevDataset."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from fixtures.model import (
    model_make_workspace,
    model_recipe,
    model_scene_counts,
    model_table,
    model_write_dataset,
)

from bevbuild.cli import main
from bevbuild.model import load_predictor

pytestmark = pytest.mark.usefixtures("model_one_thread")


def _log(model_dir):
    return [json.loads(line) for line in (model_dir / "log.jsonl").read_text().splitlines()]


def _recipe_file(tmp_path, **sections):
    import tomli_w

    recipe = model_recipe(**sections)
    path = tmp_path / "recipe.toml"
    path.write_text(tomli_w.dumps(recipe.dump()))
    return str(path)


def test_cli_trains_and_resumes(tmp_path, model_workspace, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(model_workspace.root, ws)
    recipe = _recipe_file(tmp_path)
    rc = main(["-w", str(ws), "-p", recipe, "train", "--steps", "3", "-q"])
    assert rc == 0, capsys.readouterr().err
    model_dir = ws / "models" / "hvae"
    assert {"checkpoint.pt", "model.json", "recipe.toml", "log.jsonl", "curves.png"} <= {
        p.name for p in model_dir.iterdir()
    }
    assert "model hash" in capsys.readouterr().out
    rc = main(["-w", str(ws), "-p", recipe, "train", "--steps", "5", "--resume", "-q"])
    assert rc == 0
    assert [r["step"] for r in _log(model_dir)] == [1, 2, 3, 4, 5]
    meta = json.loads((model_dir / "model.json").read_text())
    assert meta["dataset"]["downsample"] == 1 and meta["dataset"]["hash"]
    pred = load_predictor(model_dir)
    assert pred.step == 5 and pred.input_mode == "counts"


@pytest.mark.parametrize("problem", ["missing", "dim", "grid"])
def test_cli_bad_dataset_is_one_line_error(tmp_path, capsys, problem):
    from bevbuild.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    if problem == "dim":
        model_make_workspace(ws.root, n=3, dim=64)
    elif problem == "grid":
        model_make_workspace(ws.root, n=3, grid=32)
    rc = main(["-w", str(ws.root), "-p", _recipe_file(tmp_path), "train", "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("error: ")
    expected = {
        "missing": "no training dataset",
        "dim": "64-d but model config 'tiny' is 384-d",
        "grid": "downsample = 2",
    }[problem]
    assert expected in err


def test_cli_downsample_trains_on_pooled_maps(tmp_path, capsys):
    from bevbuild.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    p, f = model_scene_counts(3, 32, seed=1)
    model_write_dataset(ws.dataset("train"), p, f, model_table())
    recipe = _recipe_file(tmp_path, train={"downsample": 2, "steps": 2})
    assert main(["-w", str(ws.root), "-p", recipe, "train", "-q"]) == 0
    pred = load_predictor(ws.model("hvae"))
    assert pred.downsample == 2 and pred.grid_size == 16
    assert np.isfinite(json.loads((ws.model("hvae") / "model.json").read_text())["last"]["loss"])
