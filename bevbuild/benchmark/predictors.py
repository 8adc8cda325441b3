"""The predictor protocol and how `bevbuild benchmark` finds a predictor.

A predictor is any object with

    sample(x, n) -> draws      x float32 (B, D, H, W): unit vectors where observed, zero
                               vectors elsewhere; draws (B, n, D, H, W), any float dtype

and, optionally (checked, not required):

- `downsample` (int, default 1): the pooling of the maps it reads and writes; it is given x
  pooled by f and its draws are upsampled f x f (nearest) before scoring;
- `deterministic` (bool, default False): every draw is the same, so one is drawn and scored
  as the best of every n;
- `device`: where x is put (default the CPU);
- `sample_head(x, n) -> (h (B, n, K, H, W), W (D, K), b (D,))`: the draws as normalise(W h + b)
  before they are formed, a fast path for models with a 1x1 output head;
- `identity() -> dict`: what to record in results.json to tell this predictor's versions apart;
- `unconditional(n, temperature) -> (n, D, H, W)`: maps for the report's Figure 6.

`--predictor SPEC` (or `[benchmark] predictor`) names one: `present`, `nearest` or `jitter`
(the baselines), an entry point of the group `bevbuild.predictors`, or `module:attr`. `attr` is a
predictor or a zero-argument callable (a class, a factory) returning one.

The predictor under test (`Scored`) is a store (`--predictions`), a spec, a predictor object
or the workspace's trained model; on each split it is scored as a `scoring.Method`, checked
against the split before any draw.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import BevbuildError
from ..store_reads import one_line
from .inputs import SplitReader, evaluation_splits, scored_indices
from .scoring import HeadDraws, Method

ENTRY_POINT_GROUP = "bevbuild.predictors"
BASELINES = ("present", "nearest", "jitter")


def baseline(name: str, seed: int = 0, embedding_table=None):
    """A baseline predictor by name; `jitter` is seeded and, given a counts dataset's (C, D)
    embedding table, scored in the table's span (`Jitter.sample_head`)."""
    from .. import baselines

    if name == "jitter":
        basis = None if embedding_table is None else baselines.embedding_basis(embedding_table)
        return baselines.Jitter(seed, basis)
    return {"present": baselines.Present, "nearest": baselines.Nearest}[name]()


def _entry_points() -> dict:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _instantiate(obj, spec: str):
    if isinstance(obj, type) or (not hasattr(obj, "sample") and callable(obj)):
        try:
            obj = obj()
        except Exception as exc:  # a third party's constructor: any failure is theirs
            raise BevbuildError(f"predictor {spec!r}: calling it failed ({exc})") from None
    if not callable(getattr(obj, "sample", None)):
        raise BevbuildError(
            f"predictor {spec!r} has no sample(x, n) method (docs/benchmarking-your-model.md)"
        )
    downsample = _attr(obj, "downsample", spec, 1)
    if not isinstance(downsample, int) or isinstance(downsample, bool) or downsample < 1:
        raise BevbuildError(f"predictor {spec!r}: downsample must be a positive int")
    _attr(obj, "deterministic", spec)
    device_of(obj, spec)  # (a device property that raises, or no such device: said here)
    return obj


def _import(spec: str):
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise BevbuildError(f"predictor {spec!r}: expected module:attr")
    if "" not in sys.path and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, "")  # as `python -m` does: modules of the working directory
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise BevbuildError(f"predictor {spec!r}: cannot import {module_name!r} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise BevbuildError(f"predictor {spec!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def resolve_predictor(spec: str):
    """The predictor named by `spec` (a baseline, an entry point or module:attr)."""
    if spec in BASELINES:
        return baseline(spec)
    if ":" in spec:
        return _instantiate(_import(spec), spec)
    eps = _entry_points()
    if spec not in eps:
        known = ", ".join(sorted([*BASELINES, *eps]))
        raise BevbuildError(
            f"no predictor {spec!r}: not module:attr, a baseline or an entry point of"
            f" {ENTRY_POINT_GROUP!r} (known: {known})"
        )
    try:
        obj = eps[spec].load()
    except Exception as exc:  # a third party's import: any failure is theirs
        raise BevbuildError(f"predictor {spec!r}: loading its entry point failed ({exc})") from None
    return _instantiate(obj, spec)


def _attr(predictor, attr: str, name: str, default=None):
    """`predictor.attr`; a property that raises is one line naming the predictor."""
    try:
        return getattr(predictor, attr, default)
    except Exception as exc:  # a third party's property: any failure is theirs
        raise BevbuildError(
            f"predictor {name!r}: reading .{attr} failed ({one_line(exc)})"
        ) from None


def _call(name: str, what: str, fn, *args):
    """fn(*args), a third party's method: any failure is one line naming the predictor."""
    try:
        return fn(*args)
    except BevbuildError:
        raise
    except Exception as exc:  # a third party's code: any failure is theirs
        raise BevbuildError(f"predictor {name!r}: {what} failed ({one_line(exc)})") from None


def describe(predictor, name: str) -> dict:
    """What results.json records of a predictor; `identity()` is called here, before any
    scoring, and must give a dict of JSON values (results.json records it)."""
    identity = _attr(predictor, "identity", name)
    out = {
        "name": name,
        "class": f"{type(predictor).__module__}.{type(predictor).__qualname__}",
        "downsample": downsample_of(predictor, name),
        "deterministic": is_deterministic(predictor, name),
    }
    if callable(identity):
        value = _call(name, "identity()", identity)
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise BevbuildError(
                f"predictor {name!r}: identity() returned what results.json cannot hold"
                f" ({one_line(exc)}); return a dict of JSON values"
            ) from None
        if not isinstance(value, dict):
            raise BevbuildError(
                f"predictor {name!r}: identity() returned {type(value).__name__}, not a dict"
            )
        out["identity"] = value
    return out


def downsample_of(predictor, name: str | None = None) -> int:
    return int(_attr(predictor, "downsample", name or type(predictor).__qualname__, 1))


def is_deterministic(predictor, name: str | None = None) -> bool:
    return bool(_attr(predictor, "deterministic", name or type(predictor).__qualname__, False))


def device_of(predictor, name: str | None = None):
    """Where the predictor's x is put: its `device` (default the CPU), checked to be one this
    machine has (a tensor is made there), so a wrong device is one line before any scoring."""
    name = name or type(predictor).__qualname__
    dev = _attr(predictor, "device", name)
    if dev is None:
        return torch.device("cpu")
    try:
        device = torch.device(dev)
        torch.empty(1, device=device)
    except Exception as exc:  # torch raises RuntimeError, AssertionError, TypeError, ...
        raise BevbuildError(
            f"predictor {name!r}: device {str(dev)!r} is not usable here ({one_line(exc)})"
        ) from None
    return device


def unconditional_of(predictor, name: str, n: int, temperature: float):
    """The predictor's optional `unconditional(n, temperature)` maps for the report's Figure
    6 as (n, D, H, W) float32 on the CPU, checked (a tensor of that shape, finite); None when
    it has none. A failure is one line naming the predictor, not a traceback after scoring."""
    draw = _attr(predictor, "unconditional", name)
    if not callable(draw):
        return None
    maps = _call(name, f"unconditional({n}, {temperature})", draw, n, temperature)
    shape = tuple(maps.shape) if isinstance(maps, torch.Tensor) else None
    if shape is None or len(shape) != 4 or shape[0] != n:
        got = f"shape {shape}" if shape is not None else type(maps).__name__
        raise BevbuildError(
            f"predictor {name!r}: unconditional({n}, {temperature}) returned {got},"
            f" expected a tensor ({n}, D, H, W)"
        )
    maps = maps.detach().float().cpu()
    if not torch.isfinite(maps).all():
        raise BevbuildError(
            f"predictor {name!r}: unconditional({n}, {temperature}) returned values that"
            " are not finite (NaN or inf)"
        )
    return maps


def predictor_method(name: str, predictor) -> Method:
    """A protocol predictor as a Method: its draws, its downsample and whether it is
    deterministic; a failure of its code is one line naming it."""
    head = getattr(predictor, "sample_head", None)

    def draw_batch(x, _start, k):
        try:
            return HeadDraws(*head(x, k)) if callable(head) else predictor.sample(x, k)
        except BevbuildError:
            raise
        except Exception as exc:  # a third party's model: any failure is theirs, said in a line
            call = "sample_head" if callable(head) else "sample"
            raise BevbuildError(
                f"predictor {name!r}: {call}(x, {k}) failed ({type(exc).__name__}: {exc})"
            ) from None

    def draw(_index, x, start, k):
        return draw_batch(x, start, k)

    return Method(
        name, draw, downsample_of(predictor), is_deterministic(predictor), draw_batch=draw_batch
    )


@dataclass(frozen=True)
class Scored:
    """The predictor under test: its name, the object (None for a store), what results.json
    records of it, and the device its maps live on."""

    name: str
    predictor: object | None
    description: dict
    device: torch.device
    store: object | None = None


def workspace_model(ws, recipe, model: str | None, device: str) -> Scored:
    """The workspace's trained model `model` (default the recipe's), loaded on `device`."""
    from ..model.checkpoint import checkpoint_path
    from ..model.predictor import HVAEPredictor, load_predictor

    name = model or recipe.model.name
    model_dir = ws.model(name)
    if not checkpoint_path(model_dir).is_file():
        raise BevbuildError(f"no trained model {name!r}; run `bevbuild train`", model_dir)
    predictor = HVAEPredictor(
        load_predictor(model_dir, device=device), recipe.benchmark.temperature
    )
    desc = describe(predictor, name)
    return Scored(name, predictor, desc, torch.device(predictor.device))


def reserved_names(recipe) -> dict[str, str]:
    """The names a predictions store may not take, with whose they are: the baselines' and
    the workspace model's (its column in results.json and its report)."""
    return {recipe.model.name: "the workspace model's", **dict.fromkeys(BASELINES, "a baseline's")}


def choose(
    ws, recipe, *, model=None, predictor=None, predictions=None, device="auto", name=None
) -> Scored:
    """The predictor `benchmark` scores: a store, a spec, a predictor object (named `name`,
    default its class's name), or the workspace's model."""
    if predictor is not None and not isinstance(predictor, str):
        return scored_object(predictor, name, model=model, predictions=predictions)
    spec = predictor or recipe.benchmark.predictor
    if predictions is not None:
        if predictor is not None:
            raise BevbuildError("give --predictor or --predictions, not both")
        if model is not None:
            raise BevbuildError(
                "give --model or --predictions, not both (a store is scored as it is)"
            )
        from .stores import StoredPredictions

        store = StoredPredictions(predictions, reserved=reserved_names(recipe))
        desc = {"name": store.name, "predictions": str(Path(predictions).resolve())}
        if isinstance(store.attrs.get("identity"), dict):
            desc["identity"] = store.attrs["identity"]
        return Scored(store.name, None, desc, torch.device("cpu"), store)
    if spec is None:
        return workspace_model(ws, recipe, model, device)
    if model is not None:
        raise BevbuildError(f"give --model or a predictor ({spec!r}), not both")
    obj = resolve_predictor(spec)
    return Scored(spec, obj, describe(obj, spec), device_of(obj))


def scored_object(predictor, name=None, *, model=None, predictions=None) -> Scored:
    """A predictor object (or a class or factory returning one), scored as a spec's would be."""
    if model is not None or predictions is not None:
        raise BevbuildError("give a predictor object alone, not with a model or predictions")
    label = name or getattr(predictor, "__name__", None) or type(predictor).__name__
    obj = _instantiate(predictor, label)  # the checks a spec's object gets
    return Scored(label, obj, describe(obj, label), device_of(obj))


def check_fits(scored: Scored, reader: SplitReader, f: int) -> None:
    """A predictor that states its `dim` or `grid_size` is checked before any draw."""
    dim = getattr(scored.predictor, "dim", None)
    grid = getattr(scored.predictor, "grid_size", None)
    if isinstance(dim, int) and dim != reader.dim:
        raise BevbuildError(
            f"dataset embeddings are {reader.dim}-d, predictor {scored.name!r} reads {dim}-d",
            reader.path,
        )
    if isinstance(grid, int) and grid * f != reader.grid_size:
        raise BevbuildError(
            f"dataset grid is {reader.grid_size // f} after downsampling, the model's {grid};"
            " train a model on this recipe's datasets (`bevbuild train`)",
            reader.path,
        )


def scored_method(scored: Scored, split: str, reader: SplitReader, samples: int, indices) -> Method:
    """The predictor under test as a Method on `split`: a store's draws (checked to cover the
    scored samples) or the predictor's, its downsample and dimensions checked."""
    if scored.store is not None:
        problems = scored.store.problems(split, reader, indices)
        if problems:
            raise BevbuildError(problems[0].split(": ", 1)[1], scored.store.path)
        return scored.store.method(split, samples, reader.grid_size)
    method = predictor_method(scored.name, scored.predictor)
    reader.check_downsample(method.downsample, scored.name)
    check_fits(scored, reader, method.downsample)
    return method


def validate_predictions(path: Path, ws, recipe) -> list[str]:
    """Problems of a predictions store against the workspace's datasets (`bevbuild
    validate`), every draw read."""
    from .stores import StoredPredictions

    try:
        store = StoredPredictions(path, reserved=reserved_names(recipe))
        splits = store.splits()
    except BevbuildError as exc:
        return [str(exc)]
    if not splits:
        return [f"{path}: no split group"]
    out = []
    names = evaluation_splits(recipe)
    for split in splits:
        if split not in names:
            out.append(f"{path}: split {split!r}: not an evaluation split ({', '.join(names)})")
            continue
        dataset = ws.dataset(split)
        if not dataset.exists():
            out.append(f"{path}: split {split!r}: no dataset {dataset} in the workspace")
            continue
        reader = SplitReader(dataset)
        out += store.problems(split, reader, scored_indices(split, reader, recipe), True)
    return out


def report_name(spec: str) -> str:
    """A folder name under reports/ for a predictor spec (module:attr -> module-attr): never
    '.', '..' or hidden (a store's `name` attribute is anyone's text)."""
    name = "".join(c if c.isalnum() or c in "._-" else "-" for c in spec).lstrip(".")
    if len(name.encode()) > 120:  # (a folder name must fit the file system: cut, + a hash)
        from ..hashing import short_hash

        name = f"{name.encode()[:100].decode(errors='ignore')}-{short_hash(spec)}"
    return name or "unnamed"
