"""docs/recipes.md, generated from the recipe models.

The field comments in bevbuild/recipe.py are the one source of the options' documentation:
`python -m bevbuild.recipe_docs > docs/recipes.md` (a test keeps the two equal)."""

from __future__ import annotations

import inspect
import re
import typing

from pydantic import BaseModel

from . import recipe as r

_FIELD = re.compile(r"^\s+(\w+)\s*:.*?#\s*(.*)$")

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


def _comments(cls: type) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in inspect.getsource(cls).splitlines():
        m = _FIELD.match(line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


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
        "imported real sequence)."
    )
    lines = [
        "# Recipes",
        "",
        intro,
        "",
        "This page is generated from the field comments of `bevbuild/recipe.py`",
        "(`python -m bevbuild.recipe_docs > docs/recipes.md`).",
    ]
    for prefix, cls, title in SECTIONS:
        notes = _comments(cls)
        heading = f"[{prefix}]" if prefix else "top level"
        lines += ["", f"## `{heading}` — {title}" if prefix else f"## {title}", ""]
        lines += ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
        for name, field in cls.model_fields.items():
            key = field.alias or name
            lines.append(
                f"| `{key}` | {_type_name(field.annotation)} | {_default(field)} "
                f"| {notes.get(name, '')} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(render(), end="")
