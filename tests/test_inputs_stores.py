"""Damaged `bevbuild-bev/1` stores: `validate` reads every chunk and reports each problem in one
line; show, fit-thresholds, train and the Dataset benchmark and train read through fail in
one line naming the store and the array (exit 2, no traceback)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr
from fixtures.bench import bench_make_workspace
from fixtures.model import model_recipe

from bevbuild.cli import main
from bevbuild.dataset import validate_dataset
from bevbuild.errors import BevbuildError
from bevbuild.model.data import BevDataset

N = 4  # samples of the damaged store


def _truncate_chunk(store):
    chunk = store / "future" / "c.1.0.0.0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])


def _garbage_chunk(store):
    rng = np.random.default_rng(0)
    (store / "future" / "c.1.0.0.0").write_bytes(rng.bytes(300))


def _garbage_metadata(store):
    (store / "future" / "zarr.json").write_text('{"zarr_format": 3, "node_type": ')


def _missing_array(store):
    shutil.rmtree(store / "future")


def _fewer_futures(store):
    future = zarr.open_group(str(store), mode="r+")["future"]
    future.resize((N - 1, *future.shape[1:]))


def _smaller_futures(store):
    g = zarr.open_group(str(store), mode="r+")
    shape = g["future"].shape
    del g["future"]
    g.create_array("future", shape=(N, 8, 8, shape[3]), chunks=(1, 8, 8, shape[3]), dtype="u2")


def _mode_lies(store):
    zarr.open_group(str(store), mode="r+").attrs["mode"] = "dense"


# (damage, what the line says): each gave a traceback in every stage before
DAMAGES = {
    "truncated chunk": (_truncate_chunk, "array 'future' sample 1: unreadable chunk"),
    "garbage chunk": (_garbage_chunk, "array 'future' sample 1: unreadable chunk"),
    "garbage zarr.json": (_garbage_metadata, "array 'future': unreadable zarr.json"),
    "missing array": (_missing_array, "missing array 'future'"),
    "N differs": (_fewer_futures, "'present' (4 samples) and 'future' (3 samples)"),
    "H differs": (_smaller_futures, "array 'future' is uint16 (4, 8, 8, 29), expected"),
    "mode lies": (_mode_lies, "attribute 'mode' is 'dense', but the store holds the arrays"),
}


@pytest.fixture
def damaged(tmp_path, request):
    """(workspace root, train store, expected message) with the store damaged by `name`."""
    damage, message = DAMAGES[request.param]
    ws = bench_make_workspace(tmp_path / "ws", train=N, evaluation=2, grid=16)
    store = ws.dataset("train")
    assert validate_dataset(store) == []
    damage(store)
    return ws.root, store, message


def _one_line(capsys, rc) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2 and "Traceback" not in captured.err + captured.out, captured.err
    assert len(lines) == 1, lines
    return lines[0]


def _recipe_file(tmp_path, **sections):
    import tomli_w

    path = tmp_path / "recipe.toml"
    path.write_text(tomli_w.dumps(model_recipe(**sections).dump()))
    return str(path)


@pytest.mark.parametrize("damaged", list(DAMAGES), indirect=True)
def test_validate_reports_the_damage_in_one_line(damaged, capsys):
    _, store, message = damaged
    assert main(["validate", str(store)]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = captured.err.strip().splitlines()
    assert any(ln.startswith(f"{store}: ") and message in ln for ln in lines), lines
    assert lines[-1] == f"{store}: invalid bevbuild-bev/1 dataset ({len(lines) - 1} problem(s))"


def test_validate_reads_every_chunk_and_reports_each(tmp_path, capsys):
    ws = bench_make_workspace(tmp_path / "ws", train=N, evaluation=2, grid=16)
    store = ws.dataset("train")
    for i in (0, 2):
        (store / "present" / f"c.{i}.0.0.0").write_bytes(b"not zstd")
    (store / "future" / "c.3.0.0.0").write_bytes(b"")
    problems = validate_dataset(store)
    assert [p.split(": unreadable")[0] for p in problems] == [
        f"{store}: array 'present' sample 0",
        f"{store}: array 'present' sample 2",
        f"{store}: array 'future' sample 3",
    ]


@pytest.mark.parametrize("damaged", list(DAMAGES), indirect=True)
def test_show_fails_in_one_line_naming_store_and_array(damaged, tmp_path, capsys):
    root, store, message = damaged
    rc = main(["-w", str(root), "show", str(store), "-i", "1", "-o", str(tmp_path / "s.png")])
    line = _one_line(capsys, rc)
    assert line.startswith(f"error: {store}: ") and message in line
    assert not (tmp_path / "s.png").exists()


@pytest.mark.parametrize("damaged", list(DAMAGES), indirect=True)
def test_fit_thresholds_fails_in_one_line(damaged, tmp_path, capsys):
    root, store, message = damaged
    recipe = _recipe_file(tmp_path)
    rc = main(["-w", str(root), "-p", recipe, "fit-thresholds"])
    line = _one_line(capsys, rc)
    assert line.startswith(f"error: {store}: ") and message in line
    assert not (root / "thresholds.json").exists()


@pytest.mark.parametrize("damaged", list(DAMAGES), indirect=True)
def test_the_torch_dataset_fails_in_one_line(damaged):
    # what train and benchmark read through: opening or reading the damaged sample
    _, store, message = damaged
    with pytest.raises(BevbuildError) as exc:
        ds = BevDataset(store, mode="counts")
        for i in range(len(ds)):
            ds[i]
    text = str(exc.value)
    assert text.startswith(f"{store}: ") and message in text and "\n" not in text


@pytest.mark.usefixtures("model_one_thread")
@pytest.mark.parametrize(
    "damaged, workers",
    [("missing array", 0), ("garbage chunk", 0), ("garbage chunk", 1)],
    indirect=["damaged"],
)
def test_train_fails_in_one_line(damaged, workers, tmp_path, capsys):
    # workers = 1: the chunk is read in a DataLoader worker, whose error torch re-raises
    root, store, message = damaged
    recipe = _recipe_file(tmp_path, train={"steps": 2, "workers": workers})
    line = _one_line(capsys, main(["-w", str(root), "-p", recipe, "train", "-q"]))
    assert line.startswith(f"error: {store}: ") and message in line
