"""The predictor under test: which one `bevbuild benchmark` scores (a predictions store, a
`--predictor` spec or the workspace's trained model), and the Method it is scored as on a
split, checked against the split before any draw."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import BevbuildError
from . import predictors as P
from .scoring import Method, predictor_method
from .split import SplitReader


@dataclass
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
    desc = P.describe(predictor, name)
    return Scored(name, predictor, desc, torch.device(predictor.device))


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
        from .predictions import StoredPredictions

        store = StoredPredictions(predictions, reserved=(recipe.model.name,))
        desc = {"name": store.name, "predictions": str(Path(predictions).resolve())}
        if isinstance(store.attrs.get("identity"), dict):
            desc["identity"] = store.attrs["identity"]
        return Scored(store.name, None, desc, torch.device("cpu"), store)
    if spec is None:
        return workspace_model(ws, recipe, model, device)
    if model is not None:
        raise BevbuildError(f"give --model or a predictor ({spec!r}), not both")
    obj = P.resolve_predictor(spec)
    return Scored(spec, obj, P.describe(obj, spec), P.device_of(obj))


def scored_object(predictor, name=None, *, model=None, predictions=None) -> Scored:
    """A predictor object (or a class or factory returning one), scored as a spec's would be."""
    if model is not None or predictions is not None:
        raise BevbuildError("give a predictor object alone, not with a model or predictions")
    label = name or getattr(predictor, "__name__", None) or type(predictor).__name__
    obj = P._instantiate(predictor, label)  # the checks a spec's object gets
    return Scored(label, obj, P.describe(obj, label), P.device_of(obj))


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
