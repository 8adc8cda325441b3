"""Recipes, the CLI's error contract, and packaging of recipes/taxonomy tables in the wheel."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from bevbuild import __version__
from bevbuild.cli import main
from bevbuild.errors import BevbuildError
from bevbuild.recipe import available, load_recipe

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_recipes_parse():
    assert "quickstart" in available()
    for name in available():
        recipe = load_recipe(name)
        assert recipe.name == name
        for split, names in recipe.splits.items():
            assert names, split


def test_quickstart_has_train_and_unseen_eval_splits():
    r = load_recipe("quickstart")
    assert "train" in r.splits and r.eval_splits()
    train = set(r.splits["train"])
    assert not train & {s for e in r.eval_splits() for s in r.splits[e]}


@pytest.mark.parametrize(
    "body, expected",
    [
        ("[world]\nframez = 3\n", "unknown key 'world.framez'"),
        (
            "[accumulate]\ngrid_size = 'big'\n",
            "key 'accumulate.grid_size': input should be a valid integer",
        ),
        (
            "[world.sensor]\nchannels = 0\n",
            "key 'world.sensor.channels': input should be greater than 0",
        ),
        ("seed = [\n", "invalid TOML"),
        ("[splits]\ntrain = ['a']\nurban = ['a']\n", "sequence 'a' is in both"),
    ],
)
def test_bad_recipe_is_one_line_error_naming_file_and_key(tmp_path, body, expected, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(BevbuildError) as exc:
        load_recipe(path)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and expected in msg and "\n" not in msg
    # through the CLI: exit 2, one line, no traceback
    assert main(["--pipeline", str(path), "taxonomy", "query", "road"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_unknown_recipe_name_lists_shipped(capsys):
    assert main(["-p", "nope", "taxonomy", "query", "road"]) == 2
    assert "shipped: " in capsys.readouterr().err


def test_resolved_recipe_round_trips(tmp_path):
    r = load_recipe("quickstart")
    path = r.write_resolved(tmp_path)
    again = load_recipe(path)
    assert again.dump() == r.dump()
    assert again.section_hash("accumulate") == r.section_hash("accumulate")
    assert tomllib.loads(path.read_text())["world"]["sensor"]["channels"] > 0


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"bevbuild {__version__}"
    assert main(["--help"]) == 0
    assert "bevbuild generate-world" in capsys.readouterr().out


def test_help_imports_no_heavy_module():
    code = (
        "import sys; from bevbuild.cli import app; "
        "heavy = [m for m in ('torch', 'open3d', 'numpy', 'zarr', 'sklearn') if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_wheel_carries_recipes_and_taxonomy(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("bevbuild-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "bevbuild/_data/pipelines/quickstart.toml" in names
    assert "bevbuild/_data/taxonomy/carla.toml" in names
    assert "bevbuild/_data/taxonomy/carla.all-MiniLM-L6-v2.npz" in names
    # Installed from the wheel (not the source tree), the recipes and tables are found.
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    code = (
        "import bevbuild.resources as r, bevbuild.recipe as rc, bevbuild.taxonomy as t; "
        "print(r.data_root()); rc.load_recipe('quickstart'); print(len(t.Taxonomy.load('carla')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        cwd=tmp_path,
    )
    root, n = out.stdout.split()
    assert Path(root) == target / "bevbuild" / "_data" and n == "29"


def test_usage_error_is_a_message_not_a_traceback(capsys):
    assert main(["validate"]) == 2
    err = capsys.readouterr().err
    assert "Missing argument" in err or "Missing parameter" in err
    assert "Traceback" not in err


def test_recipe_docs_match_the_code():
    # docs/recipes.md is generated from the field comments of bevbuild/recipe.py.
    from bevbuild.recipe_docs import render

    text = render()
    assert (ROOT / "docs" / "recipes.md").read_text() == text, (
        "regenerate: python -m bevbuild.recipe_docs > docs/recipes.md"
    )
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    undocumented = [ln for ln in rows if ln.rstrip().endswith("|  |")]
    assert not undocumented, undocumented


@pytest.mark.parametrize(
    "command, literal",
    [
        ("generate-world", "[[world.sequences]]"),
        ("generate-world", "[world.sensor]"),
        ("import-logs", "[import] unknown_labels"),
        ("train", "[model] name"),
    ],
)
def test_help_shows_recipe_sections_literally(capsys, command, literal):
    """Recipe sections in help texts are not eaten as rich markup."""
    assert main([command, "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert literal in out


def test_recipe_fields_describe_themselves_and_the_cli_help_is_their_description():
    from bevbuild import recipe as r
    from bevbuild.recipe_docs import SECTIONS, help_for

    sections = [cls for _, cls, _ in SECTIONS]
    missing = [
        f"{c.__name__}.{n}"
        for c in sections
        for n, f in c.model_fields.items()
        if not f.description
    ]
    assert missing == []
    assert r.ODOMETRY_METHODS == ("kiss-icp", "open3d", "gt")
    assert help_for("accumulate", "poses").startswith("Odometry: kiss-icp, open3d")
    assert help_for("accumulate", "poses").endswith(". Default: the recipe's.")
