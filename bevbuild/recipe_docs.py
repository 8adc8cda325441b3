"""The recipe's option documentation, rendered from the models: docs/recipes.md and CLI help.

Each field's pydantic `description` (bevbuild/recipe.py) is the one text of an option:
`python -m bevbuild.recipe_docs > docs/recipes.md` renders the tables (a test keeps the two
equal) and `help_for` gives the CLI options that set a recipe field their help."""

from __future__ import annotations

import typing

from pydantic import BaseModel

from . import recipe as r

SECTIONS = [
    ("", r.Recipe, "Top level"),
    ("world", r.WorldConfig, "generate-world"),
    ("world.sensor", r.SensorConfig, "generate-world: the LiDAR"),
    (
        "world.sequences",
        r.SequenceSpec,
        "generate-world: one entry per sequence ([[world.sequences]])",
    ),
    ("import", r.ImportConfig, "import-logs"),
    ("accumulate", r.AccumulateConfig, "accumulate"),
    ("accumulate.augment", r.AugmentConfig, "accumulate: training-split augmentation"),
    ("thresholds", r.ThresholdsConfig, "fit-thresholds"),
    ("model", r.ModelSection, "train: which model"),
    ("train", r.TrainConfig, "train"),
    ("benchmark", r.BenchmarkConfig, "benchmark"),
]
_SECTION = {prefix: cls for prefix, cls, _ in SECTIONS}


def description(section: str, key: str) -> str:
    """The documentation of recipe option `key` of `section` ("" for the top level)."""
    cls = _SECTION[section]
    name = next(n for n, f in cls.model_fields.items() if (f.alias or n) == key)
    return cls.model_fields[name].description or ""


def help_for(section: str, key: str, *notes: str) -> str:
    """CLI help of an option that overrides recipe option `key` of `section`: its description
    as a sentence, then `notes` (what only the option does), then where its default comes from."""
    text = description(section, key)
    sentences = [text[:1].upper() + text[1:], *notes, "Default: the recipe's"]
    return ". ".join(s.rstrip(".") for s in sentences) + "."


def _type_name(annotation) -> str:
    text = str(annotation) if not isinstance(annotation, type) else annotation.__name__
    text = text.replace("typing.", "").replace("NoneType", "None")
    if typing.get_origin(annotation) is typing.Literal:
        return " \\| ".join(f'"{a}"' for a in typing.get_args(annotation))
    return text.replace("|", "\\|")


def _default(field) -> str:
    if field.is_required():
        return "required"
    value = field.get_default(call_default_factory=True)
    if isinstance(value, BaseModel):
        return "(section)"
    if isinstance(value, str):
        return f'"{value}"'
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value).replace("'", '"')


def render() -> str:
    intro = (
        "A recipe is a TOML file (`pipelines/<name>.toml`, or any path given to `--pipeline`) "
        "with one section per stage. Unknown keys and wrong types are one-line errors naming "
        "the file and the key. Every stage writes the resolved recipe (all defaults filled in) "
        "next to its output as `recipe.toml`, so a run can be repeated exactly. Shipped "
        "recipes: `quickstart` (the demo), `paper` (the paper's scale), `semantickitti` (an "
        "imported real sequence), `nuscenes` (imported nuScenes-lidarseg scenes), `tiny` (a "
        "smoke test of every stage, under a minute)."
    )
    lines = [
        "# Recipes",
        "",
        intro,
        "",
        "This page is generated from the field descriptions of `bevbuild/recipe.py`",
        "(`python -m bevbuild.recipe_docs > docs/recipes.md`).",
    ]
    for prefix, cls, title in SECTIONS:
        heading = f"[{prefix}]" if prefix else "top level"
        lines += ["", f"## `{heading}` — {title}" if prefix else f"## {title}", ""]
        lines += ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
        for name, field in cls.model_fields.items():
            key = field.alias or name
            lines.append(
                f"| `{key}` | {_type_name(field.annotation)} | {_default(field)} "
                f"| {description(prefix, key)} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(render(), end="")
