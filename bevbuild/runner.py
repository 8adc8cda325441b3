"""`bevbuild run`: every stage in order, skipping those with nothing new to do.

A stage is skipped while the stamp of its last complete run (`WORKSPACE/.stamps/<stage>.json`,
written once it finished) still matches: its output version (WORLD_VERSION, DATASET_VERSION),
the hash of its recipe sections (`recipe.STAGE_SECTIONS`), and the content hashes of its
inputs and of its outputs as it left them (bevbuild/content.py: a copy or a `touch` changes
nothing). A changed section reruns its stage, and the later stages only where their inputs'
content changed; an interrupted run resumes at the stage that did not finish (`train` at its
last checkpoint, for the same recipe and data).

Accumulate is keyed per split (`split_key`, recorded as the dataset attribute `inputs_key`):
only the splits whose key differs are rebuilt, so adding an evaluation split builds its dataset
and reruns the benchmark alone. `--force` reruns every stage and split and regenerates the logs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .content import ContentHashes
from .errors import BevbuildError
from .hashing import short_hash
from .progress import heartbeat
from .recipe import STAGE_SECTIONS

STAMP_FORMAT = "bevbuild-stamp/2"  # inputs and outputs by content hash (bevbuild/content.py)


@dataclass(frozen=True)
class Stage:
    name: str
    command: str  # the CLI command that runs it alone
    sections: tuple[str, ...]  # the recipe sections it reads
    inputs: Callable  # (ws, recipe) -> list[Path]
    outputs: Callable  # (ws, recipe) -> list[Path]
    run: Callable  # (ws, recipe, resume: bool, progress: bool, hashes) -> object
    enabled: Callable = lambda ws, recipe: True  # noqa: E731
    # () -> the version of the code's output (None: not versioned): other code, other bytes,
    # so a stamp of another version is not current
    version: Callable = lambda: None  # noqa: E731

    def state(self, ws, recipe, hashes: ContentHashes) -> dict:
        def fps(paths):
            return {_rel(ws, p): hashes.of(p) for p in paths}

        return {
            "version": self.version(),
            "sections": recipe.section_hash(*self.sections),
            "inputs": fps(self.inputs(ws, recipe)),
            "outputs": fps(self.outputs(ws, recipe)),
        }


def _rel(ws, path: Path) -> str:
    try:
        return str(Path(path).relative_to(ws.root))
    except ValueError:
        return str(path)


# ---- the stages -------------------------------------------------------------------------------


def _world(ws, recipe, resume, progress, hashes):
    from .world import generate_world

    # Without --force a complete log of the same spec and sensor is kept (docs/cluster.md).
    return generate_world(ws, recipe, force=not resume, progress=progress)


def _version(module: str, name: str) -> int:
    """A stage's output version (`WORLD_VERSION`, `DATASET_VERSION`), imported when needed."""
    import importlib

    return getattr(importlib.import_module(f"bevbuild.{module}"), name)


def _configs_version() -> str:
    """The shipped model configs' values: a config changed in the code retrains its model,
    as a recipe's change would."""
    import json

    from .hashing import short_hash
    from .model.config import CONFIGS

    values = {name: {**c.to_dict(), "notes": ""} for name, c in CONFIGS.items()}
    return short_hash(json.dumps(values, sort_keys=True))


def split_key(ws, recipe, split: str, hashes: ContentHashes) -> str:
    """The hash of everything the dataset of `split` is built from: the output version, its
    recipe sections (SPLIT_SECTIONS) and the dynamic filter's fit, the split's name and
    sequences, and those sequences' logs by content."""
    from .accumulate.attributes import DATASET_VERSION

    names = recipe.splits[split]
    blob = {
        "dataset_version": DATASET_VERSION,  # other code, other bytes: rebuilt
        "sections": recipe.section_hash(*SPLIT_SECTIONS),
        "max_per_class": recipe.thresholds.max_per_class,  # the dynamic filter's fit
        "split": split,
        "sequences": names,
        "logs": {name: hashes.of(ws.log(name)) for name in names},
    }
    return short_hash(json.dumps(blob, sort_keys=True))


def recorded_key(path: Path) -> str | None:
    """The `inputs_key` a dataset was built with (None: none recorded, or unreadable)."""
    from .store_reads import zarr_attributes

    try:
        key = zarr_attributes(path).get(KEY_ATTR)
    except (OSError, ValueError):
        return None
    return key if isinstance(key, str) else None


def _accumulate(ws, recipe, resume, progress, hashes):
    """Build the splits whose dataset is missing or was built from other inputs; record the
    key in each one built. Returns accumulate's result (`{"splits": {}}`: none built)."""
    from .accumulate import accumulate

    keys = {split: split_key(ws, recipe, split, hashes) for split in recipe.splits}
    stale = [s for s in recipe.splits if not resume or recorded_key(ws.dataset(s)) != keys[s]]
    if not ws.odometry.is_file():
        stale = list(recipe.splits)
    if not stale:
        return {"splits": {}}
    result = accumulate(ws, recipe, splits=stale, progress=progress)
    record_keys(ws, recipe, stale, hashes)
    return result


def record_keys(ws, recipe, splits: list[str], hashes: ContentHashes | None = None) -> None:
    """Record in each of `splits`' datasets, just built from the recipe, its split_key (after
    the store is complete: an interruption before leaves it unkeyed, so it is rebuilt)."""
    import zarr

    hashes = hashes or content_hashes(ws)
    for split in splits:
        key = split_key(ws, recipe, split, hashes)
        zarr.open_group(str(ws.dataset(split)), mode="r+").attrs[KEY_ATTR] = key
    hashes.save()


def _thresholds(ws, recipe, resume, progress, hashes):
    from .thresholds import fit_thresholds

    return fit_thresholds(ws, recipe, progress=progress)


def _train(ws, recipe, resume, progress, hashes):
    from .model.train import train

    return train(ws, recipe, resume=resume, progress=progress)


def _benchmark(ws, recipe, resume, progress, hashes):
    from .benchmark import benchmark

    return benchmark(ws, recipe, progress=progress)


def _split_logs(ws, recipe) -> list[Path]:
    return [ws.log(s) for names in recipe.splits.values() for s in names]


def _world_outputs(ws, recipe) -> list[Path]:
    return [ws.log(s.name) for s in recipe.world.sequences] or [ws.logs]


def _world_enabled(ws, recipe) -> bool:
    # A recipe without generated sequences reads logs that `import-logs` wrote, when any.
    return bool(recipe.world.sequences) or not ws.sequences()


def output_folders(ws, recipe) -> list[Path]:
    """The folders `bevbuild run` writes into, checked writable before any work; logs/ only
    when the world stage builds logs (imported logs may sit on a read-only disk)."""
    folders = [ws.root, ws.bev, ws.figures, ws.root / "models", ws.root / "reports"]
    return ([ws.logs] if _world_enabled(ws, recipe) else []) + folders


def _eval_datasets(ws, recipe) -> list[Path]:
    return [ws.dataset(s) for s in recipe.benchmark_splits()]


# A split's key hashes accumulate's sections but [splits]: it has its own name and sequences.
SPLIT_SECTIONS = tuple(s for s in STAGE_SECTIONS["accumulate"] if s != "splits")
KEY_ATTR = "inputs_key"  # the dataset attribute holding its split_key

STAGES: list[Stage] = [
    Stage(
        "world",
        "generate-world",
        STAGE_SECTIONS["world"],
        lambda ws, r: [],
        _world_outputs,
        _world,
        _world_enabled,
        lambda: _version("world.sequence", "WORLD_VERSION"),
    ),
    Stage(
        "accumulate",
        "accumulate",
        STAGE_SECTIONS["accumulate"],
        _split_logs,
        lambda ws, r: [*(ws.dataset(s) for s in r.splits), ws.odometry],
        _accumulate,
        version=lambda: _version("accumulate.attributes", "DATASET_VERSION"),
    ),
    Stage(
        "thresholds",
        "fit-thresholds",
        STAGE_SECTIONS["thresholds"],
        lambda ws, r: [ws.dataset(r.thresholds.split)],
        lambda ws, r: [ws.thresholds],
        _thresholds,
    ),
    Stage(
        "train",
        "train",
        STAGE_SECTIONS["train"],
        lambda ws, r: [ws.dataset("train")],
        lambda ws, r: [ws.model(r.model.name)],
        _train,
        version=_configs_version,
    ),
    Stage(
        "benchmark",
        "benchmark",
        STAGE_SECTIONS["benchmark"],
        lambda ws, r: [ws.thresholds, ws.model(r.model.name), *_eval_datasets(ws, r)],
        lambda ws, r: [report_folder(ws, r)],
        _benchmark,
    ),
]

STAGE_NAMES = [s.name for s in STAGES]


def report_folder(ws, recipe) -> Path:
    """The reports/ folder of the predictor the recipe scores (its model when none is named):
    what the benchmark stage writes and `bevbuild run` prints."""
    from .benchmark.predictors import report_name

    return ws.report(report_name(recipe.benchmark.predictor or recipe.model.name))


# ---- stamps -----------------------------------------------------------------------------------


def stamps_dir(ws) -> Path:
    return ws.root / ".stamps"


def _read(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == STAMP_FORMAT else None


def is_current(stage: Stage, ws, recipe, hashes: ContentHashes | None = None) -> bool:
    """Whether the stage's last complete run still matches recipe, inputs and outputs."""
    stamp = _read(stamps_dir(ws) / f"{stage.name}.json")
    if stamp is None:
        return False
    state = stage.state(ws, recipe, hashes or content_hashes(ws))
    if any(fp == "missing" for fp in state["outputs"].values()):
        return False
    return all(stamp.get(k) == state[k] for k in ("version", "sections", "inputs", "outputs"))


def _write_stamp(path: Path, data: dict) -> None:
    from .atomic import write_json

    write_json(path, {"format": STAMP_FORMAT, **data})


def content_hashes(ws) -> ContentHashes:
    """The workspace's content hashes, with their cache in the stamps folder."""
    return ContentHashes(stamps_dir(ws) / "content.json")


# ---- run --------------------------------------------------------------------------------------


@dataclass
class StageResult:
    stage: str
    status: str  # "ran" | "skipped" | "disabled"
    seconds: float = 0.0
    resumed: bool = False
    splits: list[str] | None = None  # accumulate: the splits it built
    output: object = None  # what the stage function returned (its command prints it)


def run(
    ws,
    recipe,
    *,
    force: bool = False,
    start: str | None = None,
    until: str | None = None,
    only: list[str] | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    done: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Run the stages in order, from `start` to `until` (or `only` those named), skipping
    current ones unless `force`; `done` is called with each stage that ran, as it finishes
    (`bevbuild run` prints its summary there). Returns what happened to each stage."""
    log = log or (lambda _msg: None)
    stages = _selected(start, until, only)
    hashes = content_hashes(ws)
    results = []
    for stage in stages:
        if not stage.enabled(ws, recipe):
            log(f"[dim]{stage.name}: not needed (logs were imported)[/]")
            results.append(StageResult(stage.name, "disabled"))
        elif not force and is_current(stage, ws, recipe, hashes):
            hashes.save()
            log(f"[dim]{stage.name}: up to date, skipped[/]")
            results.append(StageResult(stage.name, "skipped"))
        else:
            results.append(_run_stage(stage, ws, recipe, force, progress, hashes, log))
            if done is not None:
                done(results[-1])
    return results


def stage_name(name: str) -> str:
    """The stage `name` means: a stage's name (`world`) or its command's (`generate-world`);
    anything else is an error that names the nearest."""
    from .recipe import did_you_mean

    by_command = {s.command: s.name for s in STAGES}
    if name in STAGE_NAMES or name in by_command:
        return by_command.get(name, name)
    commands = ", ".join(by_command)
    raise BevbuildError(
        f"no stage {name!r}{did_you_mean(name, [*by_command, *STAGE_NAMES])} (stages: {commands})"
    )


def _selected(start: str | None, until: str | None, only: list[str] | None) -> list[Stage]:
    """The stages from `start` to `until`, or `only` those named (stage or command names); an
    unknown name is an error."""
    only = [stage_name(n) for n in only] if only else None
    start, until = (stage_name(n) if n else None for n in (start, until))
    stages = STAGES[
        STAGE_NAMES.index(start) if start else 0 : STAGE_NAMES.index(until) + 1 if until else None
    ]
    return [s for s in stages if s.name in only] if only else stages


def _resume_training(ws, recipe, force: bool, started: Path, before: dict) -> bool:
    """Whether to continue an interrupted training run of the same recipe on the same data.

    Only the interrupted run's own checkpoint: a finished model there may be of the recipe
    before, and a changed recipe trains afresh."""
    from .model.checkpoint import checkpoint_path, staging_dir

    prev = _read(started)
    return (
        not force
        and prev is not None
        and checkpoint_path(staging_dir(ws.model(recipe.model.name))).is_file()
        and all(prev.get(k) == before[k] for k in ("sections", "inputs"))
    )


def _run_stage(stage: Stage, ws, recipe, force, progress, hashes, log) -> StageResult:
    """Run one stage between its two stamps: `<stage>.started.json` before (what it starts
    from), `<stage>.json` once it finished (what it made)."""
    before = stage.state(ws, recipe, hashes)
    started = stamps_dir(ws) / f"{stage.name}.started.json"
    resume = not force  # keep complete per-sequence work (logs, a model's checkpoint)
    if stage.name == "train":
        resume = _resume_training(ws, recipe, force, started, before)
    _write_stamp(started, {k: before[k] for k in ("sections", "inputs")})
    (stamps_dir(ws) / f"{stage.name}.json").unlink(missing_ok=True)
    resumed = resume and stage.name == "train"
    verb = "resuming" if resumed else "running"
    log(f"[bold]{stage.name}[/]: {verb} `bevbuild {stage.command}`")
    t0 = time.perf_counter()
    with heartbeat(stage.name, enabled=progress):  # a line at least every 30 s in a log
        made = stage.run(ws, recipe, resume, progress, hashes)
    seconds = time.perf_counter() - t0
    after = stage.state(ws, recipe, hashes)
    _write_stamp(
        stamps_dir(ws) / f"{stage.name}.json",
        {
            **after,
            "sections_of": list(stage.sections),
            "seconds": round(seconds, 3),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
    )
    started.unlink(missing_ok=True)
    hashes.save()
    splits = list(made["splits"]) if stage.name == "accumulate" else None
    built = f" (splits built: {', '.join(splits) or 'none'})" if splits is not None else ""
    log(f"{stage.name}: done in {seconds:.1f} s{built}")
    return StageResult(stage.name, "ran", seconds, resumed, splits, made)
