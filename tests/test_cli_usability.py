"""The CLI as a newcomer meets it: flags without a type in the help, -w/-p after every
command, did-you-mean for recipe names, recipe keys, stages and query terms, one-line
messages without pydantic's wording, and the hint of export-inputs for training samples."""

from __future__ import annotations

import pytest
import tomli_w
import typer.main
import zarr
from fixtures.bench import bench_make_workspace, bench_recipe

from bevbuild import runner
from bevbuild.cli import app, main, validation_line
from bevbuild.recipe import SensorConfig, load_recipe


def _commands():
    """Every leaf command as its argv prefix: ["run"], ["taxonomy", "query"], …"""
    pending = [([], typer.main.get_command(app))]
    while pending:
        path, group = pending.pop()
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):
                pending.append(([*path, name], cmd))
            else:
                yield [*path, name]


COMMANDS = list(_commands())


@pytest.fixture(scope="module")
def ws_recipe(tmp_path_factory):
    """A tiny workspace (train and urban datasets) and its recipe file."""
    root = tmp_path_factory.mktemp("cli")
    ws = bench_make_workspace(root / "ws", train=4, evaluation=3, grid=8)
    recipe = bench_recipe(benchmark={"samples": 2, "figures": 0})
    return ws, str(recipe.write_resolved(root))


def test_help_shows_no_type_for_flags(capsys):
    assert len(COMMANDS) >= 12
    for argv in [[], *COMMANDS]:
        assert main([*argv, "--help"]) == 0
        out = capsys.readouterr().out
        assert "--help" in out and "<bool>" not in out, argv
    assert main(["run", "--help"]) == 0
    assert "--force " in capsys.readouterr().out  # still listed, as a flag


@pytest.mark.parametrize("argv", COMMANDS, ids=" ".join)
def test_every_command_takes_workspace_and_pipeline_after_its_name(argv):
    cmd = typer.main.get_command(app)
    for name in argv:
        cmd = cmd.commands[name]
    opts = {o for p in cmd.params for o in p.opts}
    assert {"--workspace", "-w", "--pipeline", "-p"} <= opts


def test_validate_checks_predictions_against_the_workspace_given_after_it(
    ws_recipe, tmp_path, capsys
):
    ws, recipe = ws_recipe
    args = ["-w", str(ws.root), "-p", recipe]
    inputs = tmp_path / "in.zarr"
    assert main([*args, "export-inputs", "--split", "urban", str(inputs)]) == 0
    x = zarr.open_group(str(inputs), mode="r")
    pred = zarr.open_group(str(tmp_path / "pred.zarr"), mode="w", zarr_format=3)
    pred.attrs.update({"format": "bevbuild-pred/1", "name": "copy-x"})
    group = pred.create_group("urban")
    group.attrs["dataset_fingerprint"] = x.attrs["dataset_fingerprint"]
    group.create_array("draws", data=x["present"][:][:, None])
    group.create_array("sample_id", data=x["sample_id"][:])
    store = str(tmp_path / "pred.zarr")
    capsys.readouterr()
    assert main(["validate", store, "-w", str(ws.root), "-p", recipe]) == 0
    after = capsys.readouterr().out
    assert main([*args, "validate", store]) == 0
    assert capsys.readouterr().out == after and "valid bevbuild-pred/1" in after
    # without the workspace the store's datasets are not found: -w after it was read
    empty = tmp_path / "empty"
    assert main(["validate", store, "-w", str(empty), "-p", recipe]) == 2


@pytest.mark.parametrize(
    "body, expected",
    [
        ("[accumulate]\ngrid_sise = 3\n", "key 'accumulate.grid_sise' (did you mean 'grid_size'?)"),
        ("[accumulate.augment]\ncopys = 3\n", "(did you mean 'copies'?)"),
        ("[[world.sequences]]\nname = 'a'\nscenaro = 'town'\n", "(did you mean 'scenario'?)"),
        ("[importt]\n", "unknown key 'importt' (did you mean 'import'?)"),
        ("[world]\nzzz = 1\n", "unknown key 'world.zzz'"),
    ],
)  # fmt: skip
def test_unknown_recipe_key_names_the_nearest(tmp_path, capsys, body, expected):
    path = tmp_path / "r.toml"
    path.write_text(body)
    assert main(["-p", str(path), "taxonomy", "query", "road"]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1
    if "zzz" in body:
        assert "did you mean" not in err


def test_unknown_recipe_name_names_the_nearest(capsys):
    assert main(["-p", "quickstrat", "taxonomy", "query", "road"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'quickstart'?" in err and "shipped: " in err


def test_validator_messages_have_no_pydantic_prefix(tmp_path, capsys):
    path = tmp_path / "r.toml"
    path.write_text("[world.sensor]\nvertical_fov_deg = [5, 1]\n")
    assert main(["-p", str(path), "taxonomy", "query", "road"]) == 2
    err = capsys.readouterr().err
    assert "key 'world.sensor': vertical_fov_deg must be" in err
    assert "Value error" not in err and "validation error" not in err
    with pytest.raises(ValueError) as exc:  # pydantic's, outside a recipe file
        SensorConfig(vertical_fov_deg=(5, 1))
    line = validation_line(exc.value)
    assert line.startswith("vertical_fov_deg must be [low, high]") and "\n" not in line


def test_query_near_a_term_is_refused_with_the_term(capsys):
    assert main(["taxonomy", "query", "roadd"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'road'?" in err and "--text" in err
    assert main(["taxonomy", "query", "road marking"]) == 0  # a term
    assert "note:" not in capsys.readouterr().err


def test_show_query_near_a_term_is_refused_before_drawing(ws_recipe, tmp_path, capsys):
    ws, recipe = ws_recipe
    out = tmp_path / "s.png"
    argv = ["show", str(ws.dataset("urban")), "-q", "roadd", "-o", str(out), "-w", str(ws.root)]
    assert main(argv) == 2
    assert "did you mean 'road'?" in capsys.readouterr().err and not out.exists()


def test_fit_thresholds_queries_name_the_term(ws_recipe, capsys):
    ws, recipe = ws_recipe
    argv = ["fit-thresholds", "--queries", "road,sidewalks", "-w", str(ws.root), "-p", recipe]
    assert main(argv) == 2
    assert "did you mean 'side walk'?" in capsys.readouterr().err
    assert not ws.thresholds.exists()


def test_stages_are_named_by_their_commands_or_their_old_names(ws_recipe, capsys):
    by_command = runner._selected(None, "fit-thresholds", None)
    assert [s.name for s in by_command] == ["world", "accumulate", "thresholds"]
    assert runner._selected(None, "thresholds", None) == by_command
    assert [s.name for s in runner._selected("generate-world", "world", None)] == ["world"]
    ws, recipe = ws_recipe
    args = ["-w", str(ws.root), "-p", recipe, "run"]
    assert main([*args, "--until", "fit-threshold"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'fit-thresholds'?" in err and "generate-world" in err
    assert not (ws.root / ".stamps").exists()  # refused before any work


def test_run_until_a_command_name_runs_that_stage(ws_recipe, tmp_path):
    from fixtures.bench import bench_copy_workspace

    src, recipe = ws_recipe
    ws = bench_copy_workspace(src, tmp_path / "ws")
    args = ["-w", str(ws.root), "-p", recipe, "run", "--from", "fit-thresholds"]
    assert main([*args, "--until", "fit-thresholds"]) == 0
    assert ws.thresholds.is_file()
    assert {p.name for p in (ws.root / ".stamps").glob("*.json")} >= {"thresholds.json"}
    assert not (ws.root / "models").exists() or not any((ws.root / "models").iterdir())


def test_export_inputs_of_train_names_train_samples(ws_recipe, tmp_path, capsys):
    ws, recipe = ws_recipe
    argv = ["-w", str(ws.root), "-p", recipe, "export-inputs", "--split", "train"]
    assert main([*argv, str(tmp_path / "in.zarr")]) == 2
    err = capsys.readouterr().err
    assert "[benchmark] train_samples" in err and err.count("\n") == 1
    # with train_samples set, the training samples it names are exported
    with_train = load_recipe(recipe).dump()
    with_train["benchmark"]["train_samples"] = 2
    path = tmp_path / "r.toml"
    path.write_text(tomli_w.dumps(with_train))
    argv = ["-w", str(ws.root), "-p", str(path), "export-inputs", "--split", "train"]
    assert main([*argv, str(tmp_path / "in.zarr")]) == 0
    assert zarr.open_group(str(tmp_path / "in.zarr"), mode="r")["sample_id"].shape == (2,)


def test_run_refuses_a_mistyped_recipe_query_before_any_stage(tmp_path, capsys):
    recipe = bench_recipe(thresholds={"queries": ["road", "vegetaton"]})
    path = recipe.write_resolved(tmp_path)
    empty = tmp_path / "ws"
    assert main(["-w", str(empty), "-p", str(path), "run"]) == 2
    err = capsys.readouterr().err
    assert "[thresholds] queries: query 'vegetaton'" in err
    assert "(did you mean 'vegetation'?)" in err
    assert not empty.exists()  # nothing started
