"""`bevbuild train`: fit the reference HVAE to WORKSPACE/bev/train.zarr (the stage).

Output `WORKSPACE/models/<name>/`: `checkpoint.pt` (model, EMA, optimizer, step and every RNG
state; written atomically), `model.json` (config, the dataset it was trained on, hashes),
`recipe.toml`, `log.jsonl` (one line per step) and `curves.png` (the paper's Figure 4).

The stage resolves the recipe into a config, the data and `TrainOptions`, and hands them to
`trainer.fit` (the loop, over `checkpoint.py`, `ddp.py` and `device.py`); `data.py` holds the
training data.
"""

from __future__ import annotations

from pathlib import Path

from .config import get_config
from .data import check_dataset, dataset_source, open_training_dataset
from .trainer import TrainOptions, fit

__all__ = ["train"]


def train(
    ws,
    recipe,
    *,
    model_config: str | None = None,
    steps: int | None = None,
    minutes: float | None = None,
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Train the recipe's model on WORKSPACE/bev/train.zarr into ws.model(recipe.model.name).

    `model_config` overrides `[model] config`; `steps`/`minutes` override `[train]`'s, which
    override the config's `iterations`; `[train] batch_size` overrides the config's
    (docs/model.md, "Configs and the recipe")."""
    cfg = get_config(model_config or recipe.model.config)
    if recipe.train.batch_size is not None:
        cfg = cfg.replace(batch_size=recipe.train.batch_size)
    downsample = recipe.train.downsample
    path = ws.dataset("train")
    dataset = open_training_dataset(path, downsample)
    check_dataset(cfg, dataset, path, downsample)
    if steps is None and minutes is None:
        steps, minutes = recipe.train.steps, recipe.train.minutes
    options = TrainOptions(
        seed=recipe.seed,
        steps=steps,
        minutes=minutes,
        resume=resume,
        progress=progress,
        workers=recipe.train.workers,
        checkpoint_every=recipe.train.checkpoint_every,
        log_every=recipe.train.log_every,
        dataset_info=dataset_source(path, downsample, dataset),
        recipe=recipe,
    )
    return fit(ws.model(recipe.model.name), cfg, dataset, options)
