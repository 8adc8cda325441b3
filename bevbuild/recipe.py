"""Pipeline recipes: a TOML file per recipe, one section per stage, parsed into pydantic models.

Each field's `description` is the one documentation of its option: docs/recipes.md is rendered
from it, and the CLI options that set a field take it as their help (bevbuild/recipe_docs.py).
A section that a stage reads is hashed into that stage's output, so `bevbuild run` knows what
changed.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from .errors import BevbuildError, validation_error
from .executor import Executor
from .hashing import short_hash
from .resources import pipelines_dir

# How a stage runs, not what it makes: left out of the section hashes, so a dataset built on
# Ray is up to date for `bevbuild run` where the same one built locally is.
RUN_ONLY = {"world": ("executor", "ray_address"), "accumulate": ("executor", "ray_address")}

# The recipe sections each stage's output depends on, given its inputs (which `bevbuild run`
# follows by content): the one declaration a stage's stamp, a split's key and the `recipe_hash`
# an output records are taken from. results.json's `recipe_hash` is the whole recipe.
SHARED_SECTIONS = ("seed", "taxonomy", "embeddings")
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "world": ("world", *SHARED_SECTIONS),
    "accumulate": ("accumulate", "splits", *SHARED_SECTIONS),
    "thresholds": ("thresholds", *SHARED_SECTIONS),
    "train": ("model", "train", *SHARED_SECTIONS),
    "benchmark": ("benchmark", "model", *SHARED_SECTIONS),
}
# A dataset's `recipe_hash` records how its logs were made too ([world], [import]); its stamp
# follows the logs' content instead, so the same logs regenerated rebuild no dataset.
DATASET_SECTIONS = (*SHARED_SECTIONS, "splits", "world", "import", "accumulate")

SEQUENCE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"  # a folder name: no path, nothing hidden
MAX_GRID = 1 << 15  # cells per side; what fits in memory is checked before accumulating

PAPER_QUERIES = ["road", "road marking", "sidewalk", "vegetation", "static", "drivable"]


class Section(BaseModel):
    # allow_inf_nan: every float of a recipe is finite (`resolution_m = inf` is a key error)
    model_config = ConfigDict(extra="forbid", validate_default=True, allow_inf_nan=False)


# How a stage whose unit of work is a sequence runs it (world, accumulate; docs/cluster.md).
Workers = Annotated[
    int, Field(ge=1, description="processes, one sequence each (ray: a local Ray's CPUs)")
]
ExecutorChoice = Annotated[
    Executor,
    Field(
        description="where each sequence runs: local (a process pool of workers) or ray (a Ray "
        "task)"
    ),
]
RayAddress = Annotated[
    str | None,
    Field(
        description="a running Ray cluster, HOST:PORT, for executor ray (unset: a local Ray); its "
        "workers need bevbuild and this workspace at the same path"
    ),
]


class SensorConfig(Section):
    channels: int = Field(64, gt=0, description="vertical beams")
    vertical_fov_deg: tuple[float, float] = Field(
        (-24.9, 2.0), description="lowest and highest beam elevation"
    )
    azimuth_steps: int = Field(1024, gt=0, description="horizontal samples per sweep")
    max_range_m: float = Field(80.0, gt=0, description="returns beyond this are dropped")
    mount_height_m: float = Field(1.8, gt=0, description="sensor height above the ground")
    range_noise_m: float = Field(0.01, ge=0, description="std of Gaussian range noise")
    dropout: float = Field(0.0, ge=0, lt=1, description="fraction of returns dropped at random")
    rate_hz: float = Field(10.0, gt=0, description="sweeps per second")
    motion_compensated: bool = Field(
        True, description="points in the sweep pose's frame; false: firing time's"
    )

    @model_validator(mode="after")
    def _fov_is_ordered(self) -> SensorConfig:
        lo, hi = self.vertical_fov_deg
        if not -90 < lo < hi < 90:
            raise ValueError(f"vertical_fov_deg must be [low, high] in (-90, 90), got {[lo, hi]}")
        return self


# town, highway: procedural; the others: highway-env's road networks of those names
Scenario = Literal["town", "highway", "merge", "intersection", "roundabout", "racetrack", "exit"]
SCENARIOS: tuple[str, ...] = get_args(Scenario)

# How accumulate gets the poses of a log's sweeps: the one list of odometry methods
# (accumulate and the CLI's --poses read it).
OdometryMethod = Literal["kiss-icp", "open3d", "gt"]
ODOMETRY_METHODS: tuple[str, ...] = get_args(OdometryMethod)


class SequenceSpec(Section):
    name: str = Field(pattern=SEQUENCE_NAME, description="folder under WORKSPACE/logs/")
    scenario: Scenario = Field("town", description="one of SCENARIOS (docs/world.md)")
    seed: int = Field(0, description="world seed: same seed, same bytes")
    frames: int = Field(300, gt=0, description="sweeps per sequence, at the sensor rate")


class WorldConfig(Section):
    sensor: SensorConfig = Field(SensorConfig(), description="the LiDAR ([world.sensor])")
    sequences: list[SequenceSpec] = Field(
        [], description="what generate-world builds; empty = one default"
    )
    workers: Workers = 1
    executor: ExecutorChoice = "local"
    ray_address: RayAddress = None


class ImportConfig(Section):
    unknown_labels: Literal["error", "unlabeled"] = Field(
        "error", description="or map them to unlabeled (warns)"
    )


class AugmentConfig(Section):
    copies: int = Field(
        4, ge=0, le=1000, description="K augmented copies per training sample (0 = none)"
    )
    rotation: bool = Field(True, description="uniform random heading")
    max_translation_m: float = Field(10.0, ge=0, description="translation within this radius")
    zoom_std: float = Field(0.1, ge=0, description="zoom = 1 + N(0, std), clipped")
    warp: bool = Field(True, description="the prior work's quadratic plane warp")


class AccumulateConfig(Section):
    poses: OdometryMethod = Field(
        "kiss-icp",
        description="odometry: kiss-icp, open3d (the paper's ICP) or gt (the log's poses)",
    )
    deskew: bool | None = Field(
        None, description="deskew raw sweeps by point time; unset: if sensor says raw"
    )
    grid_size: int = Field(
        128, gt=0, le=MAX_GRID, description="H = W cells (memory checked before a run)"
    )
    resolution_m: float = Field(
        0.625, gt=0, le=100, description="metres per cell (paper: 0.3125 at 256)"
    )
    fine_factor: int = Field(
        4, ge=1, le=64, description="fine world map cell = resolution_m / fine_factor"
    )
    past_horizon_m: float = Field(
        20.0, ge=0, le=1e5, description="travelled distance before the present"
    )
    future_horizon_m: float = Field(
        40.0, ge=0, le=1e5, description="travelled distance after the present"
    )
    spacing_m: float = Field(5.0, gt=0, le=1e5, description="minimum travel between two samples")
    max_height_m: float = Field(
        2.0, gt=0, le=1e3, description="points higher above the ground are dropped"
    )
    filter_dynamic: bool = Field(True, description="drop points sufficiently similar to `dynamic`")
    max_rel_translation_pct: float = Field(2.0, gt=0, description="odometry error bound")
    on_bad_odometry: Literal["exclude", "gt"] = Field(
        "gt", description="past the bound: leave out, or use gt"
    )
    augment: AugmentConfig = Field(
        AugmentConfig(), description="training-split augmentation ([accumulate.augment])"
    )
    workers: Workers = 1
    executor: ExecutorChoice = "local"
    ray_address: RayAddress = None


class ThresholdsConfig(Section):
    split: str = Field("train", description="dataset split the thresholds are fit on")
    queries: list[str] = Field(
        PAPER_QUERIES + ["dynamic"], description="queries to fit: the paper's six, dynamic"
    )
    member_fraction: float = Field(
        0.5, gt=0, le=1, description="a cell is a member at this point share"
    )
    max_per_class: int = Field(100_000, gt=0, description="positives and negatives sampled, each")


class ModelSection(Section):
    name: str = Field("hvae", pattern=SEQUENCE_NAME, description="folder under WORKSPACE/models/")
    config: str = Field("small", description="paper | small | tiny")


class TrainConfig(Section):
    """How long and how `train` runs; the model's own hyperparameters are its config's
    (bevbuild/model/config.py). Precedence: the CLI's --steps/--minutes, then `steps`/`minutes`
    here, then the config's `iterations`; `batch_size` here, when set, replaces the config's
    (docs/model.md, "Configs and the recipe")."""

    steps: int | None = Field(
        None, gt=0, description="total steps to reach (neither: the config's)"
    )
    minutes: float | None = Field(
        None, gt=0, description="or stop after this much wall time of a run"
    )
    batch_size: int | None = Field(
        None, gt=0, description="maps a step, all processes (unset: config's)"
    )
    workers: int = Field(0, ge=0, description="DataLoader workers")
    downsample: int = Field(1, ge=1, description="train on maps pooled by this factor")
    log_every: int = Field(10, gt=0, description="steps between progress-bar updates")
    checkpoint_every: int = Field(
        200, gt=0, description="steps between checkpoints (and at the end)"
    )


class BenchmarkConfig(Section):
    samples: int = Field(32, gt=0, description="N draws per map, scored best of n = 1, 2, 4, …, N")
    queries: list[str] = Field(
        PAPER_QUERIES, description="query semantics scored (the paper's six)"
    )
    splits: list[str] | None = Field(
        None, description="evaluation splits to score; default every non-train split"
    )
    figures: int = Field(4, ge=0, description="qualitative examples per split")
    max_samples: int | None = Field(
        None, gt=0, description="score this many per split, evenly spaced"
    )
    train_samples: int = Field(
        0,
        ge=0,
        description="also score this many random original (copy 0) training samples, as split"
        " `train` (the paper's Table 3 scores 200), so memorising and generalising can be told"
        " apart; 0: none",
    )
    predictor: str | None = Field(
        None,
        description="score this predictor instead of the trained model: module:attr, an entry "
        "point of bevbuild.predictors, or a baseline (present, nearest, jitter); unset: the model",
    )
    batch_size: int = Field(
        1,
        ge=1,
        description="maps given to the predictor under test in one sample(x, n) call (B); the"
        " scores are those of B = 1 for a predictor whose draws of a map do not depend on the"
        " other maps of its batch (the reference HVAE's noise does: its draws differ)",
    )
    temperature: float = Field(
        1.0,
        gt=0,
        description="the trained model's sampling temperature: its posterior-matching latents'"
        " noise scaled by this (1: the distribution as trained); recorded in results.json",
    )


class Recipe(Section):
    name: str = Field("unnamed", description="the recipe's name (shipped recipes: the file name)")
    description: str = Field("", description="one line on what the recipe builds")
    seed: int = Field(
        0, description="seed of sampling, augmentation and training (worlds have their own)"
    )
    taxonomy: str = Field("carla", description="a table in taxonomy/ or a path to one")
    embeddings: str | None = Field(
        None, description="an embeddings .npz from `taxonomy embed`; default shipped"
    )
    splits: dict[str, list[str]] = Field(
        {}, description="split name -> sequence ids; `train` is augmented"
    )
    world: WorldConfig = Field(WorldConfig(), description="generate-world")
    import_: ImportConfig = Field(ImportConfig(), alias="import", description="import-logs")
    accumulate: AccumulateConfig = Field(AccumulateConfig(), description="accumulate")
    thresholds: ThresholdsConfig = Field(ThresholdsConfig(), description="fit-thresholds")
    model: ModelSection = Field(
        ModelSection(), description="which model train builds and benchmark scores"
    )
    train: TrainConfig = Field(TrainConfig(), description="train")
    benchmark: BenchmarkConfig = Field(BenchmarkConfig(), description="benchmark")

    model_config = ConfigDict(extra="forbid", validate_default=True, populate_by_name=True)

    # Where the recipe came from, for messages (not part of the recipe itself).
    _source: str = "<defaults>"

    @field_validator("splits")
    @classmethod
    def _splits_are_disjoint(cls, splits: dict[str, list[str]]) -> dict[str, list[str]]:
        seen: dict[str, str] = {}
        for split, names in splits.items():
            if not re.match(SEQUENCE_NAME, split):  # bev/<split>.zarr, reports name it
                raise ValueError(
                    f"split {split!r} is not a folder name (letters, digits, '.', '_', '-')"
                )
            if not names:
                raise ValueError(f"split {split!r} lists no sequence (a split needs at least one)")
            odd = [n for n in names if not re.match(SEQUENCE_NAME, n)]
            if odd:
                raise ValueError(
                    f"split {split!r} names sequence {odd[0]!r}, not a folder name under "
                    "logs/ (letters, digits, '.', '_', '-')"
                )
            twice = sorted({n for n in names if names.count(n) > 1})
            if twice:
                raise ValueError(f"split {split!r} lists sequence {twice[0]!r} twice")
            for name in names:
                if name in seen and seen[name] != split:
                    raise ValueError(f"sequence {name!r} is in both {seen[name]!r} and {split!r}")
                seen[name] = split
        return splits

    @property
    def source(self) -> str:
        return self._source

    def eval_splits(self) -> list[str]:
        return [s for s in self.splits if s != "train"]

    def benchmark_splits(self) -> list[str]:
        """The splits `benchmark` scores: `[benchmark] splits`, else every split but train;
        then `train` where `[benchmark] train_samples` asks for it and the recipe has one."""
        names = list(self.benchmark.splits or self.eval_splits())
        if self.benchmark.train_samples and "train" in self.splits and "train" not in names:
            names.append("train")
        return names

    def dump(self) -> dict:
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)

    def section_hash(self, *sections: str) -> str:
        """A short hash of the named sections (all of the recipe when none are named)."""
        data = self.dump()
        for section, keys in RUN_ONLY.items():
            for key in keys:
                data.get(section, {}).pop(key, None)
        picked = {k: data.get(k) for k in sections} if sections else data
        blob = json.dumps(picked, sort_keys=True, separators=(",", ":")).encode()
        return short_hash(blob)

    def write_resolved(self, directory: str | Path, name: str = "recipe.toml") -> Path:
        """Write the recipe with every default filled in, so the run can be repeated exactly."""
        import tomli_w

        from .atomic import write_text

        path = Path(directory) / name
        header = f"# resolved from {self.source}; hash {self.section_hash()}\n"
        write_text(path, header + tomli_w.dumps(self.dump()))
        return path


def available() -> list[str]:
    return sorted(p.stem for p in pipelines_dir().glob("*.toml"))


def nearest(word: str, choices) -> str | None:
    """The choice a mistyped `word` most likely meant (difflib's ratio ≥ 0.6), else None."""
    import difflib

    near = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return near[0] if near else None


def did_you_mean(word: str, choices) -> str:
    """` (did you mean 'X'?)` with the choice nearest to a mistyped `word`, else ``."""
    near = nearest(word, choices)
    return f" (did you mean {near!r}?)" if near else ""


def _model_of(annotation) -> type[BaseModel] | None:
    """The pydantic model inside a field's annotation (`list[SequenceSpec]`: SequenceSpec)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        if (model := _model_of(arg)) is not None:
            return model
    return None


def _keys_at(loc: tuple) -> list[str]:
    """The keys the recipe allows beside the last element of `loc` (a key path)."""
    model: type[BaseModel] | None = Recipe
    for part in loc[:-1]:
        if isinstance(part, int):  # an item of a list, [[world.sequences]]
            continue
        fields = {f.alias or name: f for name, f in model.model_fields.items()}
        model = _model_of(fields[part].annotation) if part in fields else None
        if model is None:
            return []
    return [f.alias or name for name, f in model.model_fields.items()]


def _did_you_mean_key(loc: tuple) -> str:
    """` (did you mean 'K'?)` for an unknown key at `loc`, K a key allowed there."""
    return did_you_mean(str(loc[-1]), _keys_at(loc))


def parse_recipe(data: dict, source: str) -> Recipe:
    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, source, suggest=_did_you_mean_key) from None
    recipe._source = source
    return recipe


def load_recipe(name_or_path: str | Path | None = None) -> Recipe:
    """A recipe from a TOML file, or by name from the shipped `pipelines/`."""
    name_or_path = "quickstart" if name_or_path is None else str(name_or_path)
    path = Path(name_or_path)
    if not path.is_file():
        shipped = pipelines_dir() / f"{name_or_path}.toml"
        if not shipped.is_file():
            near = nearest(path.name, available())
            hint = f"did you mean {near!r}? " if near else ""
            raise BevbuildError(
                f"no such recipe file or shipped recipe ({hint}shipped: {', '.join(available())})",
                name_or_path,
            )
        path = shipped
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise BevbuildError(f"invalid TOML: {exc}", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BevbuildError(f"cannot read recipe: {exc}", path) from None
    return parse_recipe(data, str(path))
