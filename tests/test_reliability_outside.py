"""What a store from outside can do to a reader (docs/reliability.md, "Stores and predictors
from outside"): a predictions store or a dataset whose metadata asks for more memory than
there is, a chunk that is a device, missing or not finite, a damaged array: each is one line
and exit 2 in `validate` and `benchmark` (and `show` for a dataset), before any chunk is
decoded where the metadata alone says it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import zarr
from fixtures.bench import bench_make_workspace, bench_recipe

from bevbuild.cli import main
from bevbuild.content import ContentHashes
from bevbuild.thresholds import fit_thresholds

S, N, G, D = 3, 2, 16, 384  # the urban split's samples, draws stored, grid, embedding dim


@pytest.fixture(scope="module")
def outside_ws(tmp_path_factory):
    """A workspace with train/urban datasets and thresholds, and a recipe file scoring 2
    draws without figures (tests copy it before writing)."""
    root = tmp_path_factory.mktemp("outside")
    ws = bench_make_workspace(root / "ws", train=6, evaluation=S, grid=G)
    recipe = bench_recipe(benchmark={"samples": N, "figures": 0})
    fit_thresholds(ws, recipe, progress=False)
    recipe.write_resolved(root)
    return ws, str(root / "recipe.toml")


def _store(path, ws, draws=None, chunks=(1, 1, G, G, D)):
    """A bevbuild-pred/1 store of the urban split: one chunk per sample and draw, every chunk
    written; draws default to x itself for both draws (finite unit vectors)."""
    from bevbuild.benchmark.inputs import SplitReader

    reader = SplitReader(ws.dataset("urban"))
    if draws is None:
        xs = [reader.sample(i, [1], "cpu")[0][0].permute(1, 2, 0).numpy() for i in range(S)]
        draws = np.repeat(np.stack(xs)[:, None], N, axis=1).astype(np.float16)
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.attrs.update({"format": "bevbuild-pred/1", "name": "outside"})
    g = root.create_group("urban")
    g.attrs["dataset_fingerprint"] = ContentHashes().of(ws.dataset("urban"))
    g.create_array("draws", data=draws, chunks=chunks, config={"write_empty_chunks": True})
    g.create_array("sample_id", data=np.arange(S, dtype=np.int64))
    return path


def _edit_meta(path, change):
    meta = json.loads((path / "zarr.json").read_text())
    change(meta)
    (path / "zarr.json").write_text(json.dumps(meta))


def _huge_chunks(store):  # 532 KB on disk, 15.7 GB asked in the report of this defect
    def change(meta):
        meta["chunk_grid"]["configuration"]["chunk_shape"] = [10**8, 1, G, G, D]

    _edit_meta(store / "urban" / "draws", change)


def _huge_sample_id(store):  # 32 KB on disk, 74.5 GiB asked by reading the ids
    _edit_meta(store / "urban" / "sample_id", lambda m: m.update(shape=[10**10]))
    _edit_meta(store / "urban" / "draws", lambda m: m.update(shape=[10**10, N, G, G, D]))


def _huge_samples(store):
    _edit_meta(store / "urban" / "draws", lambda m: m.update(shape=[10**10, N, G, G, D]))


def _nan_draw(store):
    zarr.open_group(str(store), mode="r+")["urban/draws"][1, 1, 3, 4, 5] = np.nan


def _inf_draw(store):
    zarr.open_group(str(store), mode="r+")["urban/draws"][2, 0, 0, 0, 0] = -np.inf


def _missing_chunk(store):  # a writer that stopped half-way
    (store / "urban" / "draws" / "c" / "2" / "1" / "0" / "0" / "0").unlink()


def _garbage_chunk(store):
    chunk = store / "urban" / "draws" / "c" / "1" / "0" / "0" / "0" / "0"
    chunk.write_bytes(np.random.default_rng(0).bytes(500))


def _oversized_chunk(store):  # larger than its 196 KB chunk could ever compress to
    chunk = store / "urban" / "draws" / "c" / "2" / "0" / "0" / "0" / "0"
    chunk.write_bytes(np.random.default_rng(1).bytes(400_000))


def _garbage_meta(store):
    (store / "urban" / "draws" / "zarr.json").write_text('{"zarr_format": 3, "node_type": ')


def _unknown_codec(store):
    _edit_meta(store / "urban" / "draws", lambda m: m["codecs"].append({"name": "nosuchcodec"}))


def _odd_dtype(store):  # a dtype numpy has no name for
    _edit_meta(store / "urban" / "draws", lambda m: m.update(
        data_type="string", fill_value="", codecs=[{"name": "vlen-utf8"}]))  # fmt: skip


def _odd_shape(store):
    _edit_meta(store / "urban" / "draws", lambda m: m.update(shape=[S, N, -G, G, D]))


def _symlink_loop(store):
    shutil.rmtree(store / "urban" / "draws")
    os.symlink("draws", store / "urban" / "draws")


def _chunk_loop(store):
    chunk = store / "urban" / "draws" / "c" / "0" / "1" / "0" / "0" / "0"
    chunk.unlink()
    os.symlink(chunk.name, chunk)


def _chunk_is_a_folder(store):
    chunk = store / "urban" / "draws" / "c" / "0" / "0" / "0" / "0" / "0"
    chunk.unlink()
    chunk.mkdir()


# damage -> what the one line says; each passed `validate` or gave a traceback before
DAMAGES = {
    "huge chunk shape": (_huge_chunks, "needs about 19660.8 GB to read one sample"),
    "sample_id of 1e10": (_huge_sample_id, "draws hold 10000000000 samples, more than the"),
    "draws of 1e10 samples": (_huge_samples, "draws hold 10000000000 samples, more than the"),
    "NaN draw": (_nan_draw, "sample 1: 1 draw values are not finite"),
    "-inf draw": (_inf_draw, "sample 2: 1 draw values are not finite"),
    "missing chunk": (_missing_chunk, "array 'draws': chunk c/2/1/0/0/0 is missing"),
    "garbage chunk": (_garbage_chunk, "array 'draws' sample 1: unreadable chunk"),
    "oversized chunk": (_oversized_chunk, "chunk c/2/0/0/0/0 is 400000 bytes, more than a"),
    "garbage zarr.json": (_garbage_meta, "array 'draws': unreadable zarr.json"),
    "unknown codec": (_unknown_codec, "array 'draws': unreadable zarr.json"),
    "odd dtype": (_odd_dtype, "draws are StringDType(), expected float16"),
    "odd shape": (_odd_shape, "array 'draws': unreadable zarr.json (ValueError: Expected all"),
    "symlink loop": (_symlink_loop, "array 'draws' is a symlink loop"),
    "chunk symlink loop": (_chunk_loop, "chunk c/0/1/0/0/0 is a symlink loop"),
    "chunk a folder": (_chunk_is_a_folder, "chunk c/0/0/0/0/0 is not a regular file"),
}


def _one_line(capsys, rc) -> str:
    captured = capsys.readouterr()
    assert rc == 2 and "Traceback" not in captured.err + captured.out, captured.err
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_predictions_store_is_one_line_in_validate_and_benchmark(
    outside_ws, tmp_path, capsys, damage
):
    ws, recipe = outside_ws
    change, message = DAMAGES[damage]
    store = _store(tmp_path / "pred.zarr", ws)
    args = ["-w", str(ws.root), "-p", recipe]
    assert main([*args, "validate", str(store)]) == 0
    capsys.readouterr()
    change(store)
    assert main([*args, "validate", str(store)]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = captured.err.strip().splitlines()
    assert any(message in line for line in lines[:-1]), lines
    assert lines[-1].startswith(f"{store}: invalid bevbuild-pred/1 predictions")
    reports = ws.root / "reports"
    before = sorted(reports.rglob("*")) if reports.exists() else []
    line = _one_line(capsys, main([*args, "benchmark", "--predictions", str(store)]))
    assert line.startswith(f"error: {store}: ") and message in line, line
    assert (sorted(reports.rglob("*")) if reports.exists() else []) == before  # no report


def test_a_chunk_that_is_the_zero_device_is_refused_unread(outside_ws, tmp_path):
    """A chunk symlinked to /dev/zero grew benchmark past 6 GB: now it is refused before it is
    read, in a process whose address space is capped at 6 GB (the old reader fails there)."""
    ws, recipe = outside_ws
    store = _store(tmp_path / "pred.zarr", ws)
    chunk = store / "urban" / "draws" / "c" / "1" / "1" / "0" / "0" / "0"
    chunk.unlink()
    os.symlink("/dev/zero", chunk)
    for command in (["validate", str(store)], ["benchmark", "--predictions", str(store)]):
        err = _capped(["-w", str(ws.root), "-p", recipe, *command])
        assert "chunk c/1/1/0/0/0 is not a regular file (a device" in err


def _capped(args) -> str:
    """The CLI in a process of at most 6 GB of address space: stderr of its exit 2, one line
    then the summary at most, no traceback."""
    cap = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30));"
        " from bevbuild.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    done = subprocess.run(
        [sys.executable, "-c", cap, *args], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
    return done.stderr


def test_validate_calls_a_broken_store_a_zarr_store_not_a_dataset(outside_ws, tmp_path, capsys):
    ws, recipe = outside_ws
    store = _store(tmp_path / "pred.zarr", ws)
    (store / "zarr.json").write_text("{not json")
    assert main(["-w", str(ws.root), "-p", recipe, "validate", str(store)]) == 2
    err = capsys.readouterr().err
    assert "dataset" not in err and f"{store}: unreadable zarr.json" in err
    assert err.strip().splitlines()[-1] == f"{store}: invalid zarr store (1 problem(s))"
    (store / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group"}))
    assert main(["-w", str(ws.root), "-p", recipe, "validate", str(store)]) == 2
    err = capsys.readouterr().err
    assert "format attribute is None, not one of bevbuild-bev/1" in err and "dataset" not in err


def _rechunk_future(store, chunks):
    """The dataset's `future` rewritten with another chunk shape (the same values)."""
    g = zarr.open_group(str(store), mode="r+")
    values = np.asarray(g["future"][...])
    del g["future"]
    g.create_array("future", data=values, chunks=chunks)


def test_a_dataset_of_huge_chunks_is_refused_before_decoding(outside_ws, tmp_path, capsys):
    """show and benchmark decoded a chunk whatever its shape: one declared as 10^7 samples
    (148 GB) is refused on opening, by the metadata, as validate refuses it."""
    from fixtures.bench import bench_copy_workspace

    src, recipe = outside_ws
    ws = bench_copy_workspace(src, tmp_path / "ws")
    store = ws.dataset("urban")
    _rechunk_future(store, (S, G, G, 29))  # a layout zarr reads, not one sample per chunk
    _edit_meta(store / "future", lambda m: m["chunk_grid"]["configuration"].update(
        chunk_shape=[10**7, G, G, 29]))  # fmt: skip
    assert main(["-w", str(ws.root), "validate", str(store)]) == 2
    err = capsys.readouterr().err
    assert "array 'future' (uint16, shape (3, 16, 16, 29), chunks (10000000, 16, 16, 29))" in err
    png = tmp_path / "s.png"
    line = _one_line(capsys, main(["-w", str(ws.root), "show", str(store), "-o", str(png)]))
    assert line.startswith(f"error: {store}: array 'future'") and "needs about 14" in line
    assert not png.exists()
    line = _one_line(capsys, main(["-w", str(ws.root), "-p", recipe, "benchmark",
                                   "--predictor", "present"]))  # fmt: skip
    assert line.startswith(f"error: {store}: array 'future'") and "needs about 14" in line


def test_a_dataset_chunked_by_several_samples_is_refused_on_opening(outside_ws, tmp_path, capsys):
    from fixtures.bench import bench_copy_workspace

    src, recipe = outside_ws
    ws = bench_copy_workspace(src, tmp_path / "ws")
    store = ws.dataset("urban")
    _rechunk_future(store, (S, G, G, 29))
    png = tmp_path / "s.png"
    line = _one_line(capsys, main(["-w", str(ws.root), "show", str(store), "-o", str(png)]))
    assert "array 'future' chunks are (3, 16, 16, 29), expected one sample per chunk" in line


def test_a_dataset_chunk_that_is_a_device_is_refused_unread(outside_ws, tmp_path):
    from fixtures.bench import bench_copy_workspace

    src, _ = outside_ws
    ws = bench_copy_workspace(src, tmp_path / "ws")
    store = ws.dataset("urban")
    chunk = store / "future" / "c.1.0.0.0"
    chunk.unlink()
    os.symlink("/dev/zero", chunk)
    args = ["-w", str(ws.root), "show", str(store), "-i", "1", "-o", str(tmp_path / "s.png")]
    err = _capped(args)
    assert len(err.strip().splitlines()) == 1
    assert "array 'future': chunk c.1.0.0.0 is not a regular file (a device" in err
    assert "chunk c.1.0.0.0 is not a regular file" in _capped(["validate", str(store)])


# ---- predictors from outside: what they do besides sample() --------------------------------

FAULTY_MODULE = """
import torch


class Good:
    deterministic = True

    def sample(self, x, n):
        return x[:, None].repeat(1, n, 1, 1, 1)


class IdentityRaises(Good):
    def identity(self):
        raise RuntimeError("no version file")


class IdentityNotJson(Good):
    def identity(self):
        return {"weights": torch.ones(2)}


class UnconditionalRaises(Good):
    def unconditional(self, n, temperature):
        raise ValueError("no prior in this model")


class UnconditionalNaN(Good):
    def unconditional(self, n, temperature):
        return torch.full((n, 384, 16, 16), float("nan"))


class DeviceRaises(Good):
    @property
    def device(self):
        raise OSError("device lost")


class NoSuchDevice(Good):
    device = "nosuchdevice:3"


class MissingCuda(Good):
    device = "cuda:63"
"""

# predictor -> what the one line says after `predictor 'faulty:<name>': `
FAULTS = {
    "IdentityRaises": "identity() failed (RuntimeError: no version file)",
    "IdentityNotJson": "identity() returned what results.json cannot hold",
    "UnconditionalRaises": "unconditional(8, 0.8) failed (ValueError: no prior in this model)",
    "UnconditionalNaN": "unconditional(8, 0.8) returned values that are not finite",
    "DeviceRaises": "reading .device failed (OSError: device lost)",
    "NoSuchDevice": "device 'nosuchdevice:3' is not usable here",
    "MissingCuda": "device 'cuda:63' is not usable here",
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_a_predictor_failing_outside_sample_is_one_line_naming_it(
    outside_ws, tmp_path, monkeypatch, capsys, name
):
    """identity(), unconditional() and device raised tracebacks (identity's and
    unconditional's only after every split was scored); now one line, no report written."""
    from fixtures.bench import bench_copy_workspace

    src, _ = outside_ws
    ws = bench_copy_workspace(src, tmp_path / "ws")
    folder = tmp_path / "thirdparty"
    folder.mkdir()
    (folder / "faulty.py").write_text(FAULTY_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    bench_recipe(benchmark={"samples": 2, "figures": 1}).write_resolved(tmp_path)
    args = ["-w", str(ws.root), "-p", str(tmp_path / "recipe.toml"), "benchmark", "-q"]
    if name == "IdentityRaises":  # (once: the module's own predictor scores)
        assert main([*args, "--predictor", "faulty:Good"]) == 0
        capsys.readouterr()
    line = _one_line(capsys, main([*args, "--predictor", f"faulty:{name}"]))
    assert line == f"error: predictor 'faulty:{name}': {FAULTS[name]}" or (
        line.startswith(f"error: predictor 'faulty:{name}': {FAULTS[name]}")
    ), line
    assert not (ws.root / "reports" / f"faulty-{name}").exists()


# ---- names and paths ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "present",
        "nearest",
        "jitter",
        "hvae",
    ],
)
def test_a_store_named_as_a_baseline_or_the_model_is_refused(outside_ws, tmp_path, capsys, name):
    """A store named `present` replaced that baseline's column in results.json, one named
    `hvae` the model's report; each is refused in validate and benchmark."""
    ws, recipe = outside_ws
    store = _store(tmp_path / "pred.zarr", ws)
    zarr.open_group(str(store), mode="r+").attrs["name"] = name
    args = ["-w", str(ws.root), "-p", recipe]
    message = f"the store's name {name!r} is"
    assert main([*args, "validate", str(store)]) == 2
    assert message in capsys.readouterr().err
    line = _one_line(capsys, main([*args, "benchmark", "--predictions", str(store)]))
    assert line.startswith(f"error: {store}: {message}")


def test_export_inputs_force_replaces_only_an_inputs_store(outside_ws, tmp_path, capsys):
    """--force once replaced the workspace's own bev/urban.zarr (or any file) with the
    inputs; now it replaces only a bevbuild-inputs/1 store, and OUT inside the workspace
    takes the workspace lock."""
    from fixtures.bench import bench_copy_workspace

    src, recipe = outside_ws
    ws = bench_copy_workspace(src, tmp_path / "ws")
    base = ["-w", str(ws.root), "-p", recipe, "export-inputs", "--split", "urban", "--force"]
    dataset = ws.dataset("urban")
    before = ContentHashes().of(dataset)
    line = _one_line(capsys, main([*base, str(dataset)]))
    assert "is a zarr store but not a bevbuild-inputs/1 store ('bevbuild-bev/1')" in line
    assert ContentHashes().of(dataset) == before
    line = _one_line(capsys, main([*base, str(ws.thresholds)]))
    assert "is not a zarr store (a file or a link)" in line and ws.thresholds.is_file()
    out = ws.root / "inputs.zarr"
    assert main([*base, str(out)]) == 0 and main([*base, str(out)]) == 0  # an inputs store
    capsys.readouterr()
    code = (
        "import sys, time; from bevbuild.lock import acquire; acquire(sys.argv[1]);"
        " print('held', flush=True); time.sleep(120)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code, str(ws.root)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"held"
        line = _one_line(capsys, main([*base, str(out)]))
        assert f"workspace is in use by PID {holder.pid}" in line
        assert main([*base, str(tmp_path / "outside.zarr")]) == 0  # outside: no lock
    finally:
        holder.kill()
        holder.wait()


def test_a_sequence_named_as_the_resolved_recipe_is_refused(tmp_path, capsys):
    """A sequence named recipe.toml took logs/recipe.toml, where generate-world writes the
    resolved recipe: the workspace failed from then on."""
    import tomli_w
    from fixtures.recipes import TINY_WORLD

    data = {**TINY_WORLD, "splits": {"train": ["recipe.toml"], "urban": ["t-e"]}}
    data["world"] = {**TINY_WORLD["world"], "sequences": [
        {"name": "recipe.toml", "scenario": "town", "seed": 1, "frames": 10}]}  # fmt: skip
    recipe = tmp_path / "r.toml"
    recipe.write_text(tomli_w.dumps(data))
    ws = tmp_path / "ws"
    for command in ("generate-world", "accumulate"):
        line = _one_line(capsys, main(["-w", str(ws), "-p", str(recipe), command, "-q"]))
        assert line == (
            f"error: {ws / 'logs'}: a sequence may not be named 'recipe.toml': logs/recipe.toml"
            " is the resolved recipe the stage writes; rename the sequence"
        ), line
        assert not (ws / "logs" / "recipe.toml").exists()


# ---- what outputs record, and files a stage reads ------------------------------------------


def test_thresholds_and_checkpoints_record_no_absolute_path(tmp_path):
    """The same recipe in two workspaces gave thresholds.json and checkpoints that differ
    (each held its workspace's absolute path), so their content hashes differed too."""
    import torch
    from fixtures.model import model_make_workspace, model_recipe

    from bevbuild.model.checkpoint import load_checkpoint

    recipe = tmp_path / "recipe.toml"
    model_recipe(train={"steps": 2, "checkpoint_every": 2}).write_resolved(tmp_path)
    recorded = []
    for where in ("a", "b/deeper"):
        ws = model_make_workspace(tmp_path / where / "ws")
        args = ["-w", str(ws.root), "-p", str(recipe)]
        assert main([*args, "fit-thresholds", "-q"]) == 0
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            assert main([*args, "train", "-q"]) == 0
        finally:
            torch.set_num_threads(threads)
        model = json.loads((ws.model("hvae") / "model.json").read_text())
        ckpt = load_checkpoint(ws.model("hvae") / "checkpoint.pt")
        text = ws.thresholds.read_text() + json.dumps(model)
        assert str(tmp_path) not in text and str(tmp_path) not in json.dumps(ckpt["dataset"])
        recorded.append((ws.thresholds.read_bytes(), model["dataset"], ckpt["dataset"]))
    assert recorded[0] == recorded[1]
    assert recorded[0][1]["path"] == "bev/train.zarr"


def _taxonomy_copy(tmp_path):
    """The shipped carla taxonomy table and its embeddings, copied to `tmp_path`."""
    from bevbuild.taxonomy import Taxonomy

    tax = Taxonomy.load("carla")
    table = tmp_path / "mytax.toml"
    shutil.copy(tax.path, table)
    npz = Taxonomy.load(str(table), str(tax.embeddings_path)).default_embeddings_path()
    shutil.copy(tax.embeddings_path, npz)
    return table, npz


def test_a_damaged_or_non_finite_taxonomy_embedding_file_is_one_line(tmp_path, capsys):
    """A damaged .npz gave a traceback; NaN embeddings were loaded and made datasets that
    `validate` rejects. Both are refused when the taxonomy is loaded."""
    from bevbuild.errors import BevbuildError
    from bevbuild.taxonomy import Taxonomy

    table, npz = _taxonomy_copy(tmp_path)
    assert Taxonomy.load(str(table)).embedding_table.shape == (29, 384)
    good = npz.read_bytes()
    npz.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(BevbuildError, match="unreadable term embeddings") as exc:
        Taxonomy.load(str(table))
    assert str(exc.value).startswith(f"{npz}: ") and "\n" not in str(exc.value)
    assert "unreadable term embeddings" in _one_line(capsys, main(["taxonomy", "show", str(table)]))
    npz.write_bytes(good)
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["embeddings"] = arrays["embeddings"].copy()
    arrays["embeddings"][3, 7] = np.nan
    np.savez(npz, **arrays)
    with pytest.raises(BevbuildError, match="1 term embeddings are not finite unit vectors"):
        Taxonomy.load(str(table))


def test_names_too_long_for_the_file_system_are_one_line(tmp_path, capsys):
    """A 250-character sequence name failed deep in a stage with ENAMETOOLONG (its hidden
    temporary sibling is longer still); a store's long name makes a report folder that fits."""
    import tomli_w
    from fixtures.recipes import TINY_WORLD

    from bevbuild.benchmark.predictors import report_name

    long = "s" * 250
    data = {**TINY_WORLD, "splits": {"train": [long], "urban": ["t-e"]}}
    data["world"] = {**TINY_WORLD["world"], "sequences": [
        {"name": long, "scenario": "town", "seed": 1, "frames": 10}]}  # fmt: skip
    recipe = tmp_path / "r.toml"
    recipe.write_text(tomli_w.dumps(data))
    ws = tmp_path / "ws"
    line = _one_line(capsys, main(["-w", str(ws), "-p", str(recipe), "generate-world", "-q"]))
    assert "the sequence name 'ssssssssssssssssssssssss'... is 250 bytes, more than the 200" in line
    assert not (ws / "logs").exists() or not any((ws / "logs").iterdir())
    name = report_name("x" * 1000)
    assert len(name) <= 120 and name != report_name("x" * 999)
    (tmp_path / "reports" / f".{name}.tmp-4194304-01234567").mkdir(parents=True)  # it fits


def test_an_import_of_empty_frames_only_is_warned(tmp_path, capsys):
    """A recording whose every scan is empty was imported as if it were data."""
    from fixtures.importing import make_kitti_layout

    root = make_kitti_layout(tmp_path / "src" / "04", frames=3, points=300)["root"]
    for scan in (root / "velodyne").glob("*.bin"):
        scan.write_bytes(b"")
    for label in (root / "labels").glob("*.label"):
        label.write_bytes(b"")
    args = ["-w", str(tmp_path / "ws"), "import-logs", str(root), "--format", "semantickitti"]
    assert main([*args, "-q"]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert f"warning: {root}: all 3 frames are empty (no points)" in err, err


def test_an_inputs_store_declaring_1e10_samples_is_refused_unread(outside_ws, tmp_path):
    ws, recipe = outside_ws
    out = tmp_path / "in.zarr"
    args = ["-w", str(ws.root), "-p", recipe]
    assert main([*args, "export-inputs", "--split", "urban", "-q", str(out)]) == 0

    def change(meta):
        meta["shape"] = [10**10]
        meta["chunk_grid"]["configuration"]["chunk_shape"] = [10**10]

    _edit_meta(out / "sample_id", change)
    err = _capped([*args, "validate", str(out)])
    assert "array 'sample_id' (int64, shape (10000000000,), chunks (10000000000,)) needs" in err
