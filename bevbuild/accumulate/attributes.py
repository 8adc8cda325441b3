"""What a dataset records about how it was built: the recipe sections it depends on
(`HASHED_SECTIONS`, hashed into the attribute `recipe_hash`) and its attributes."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..recipe import DATASET_SECTIONS
from .bev import fine_cell
from .odometry import odometry_fallback

if TYPE_CHECKING:
    from ..recipe import Recipe

# Bump when the same recipe and logs would give other bytes (as the world's WORLD_VERSION): it is
# in each dataset's attributes, in the key `bevbuild run` compares (runner.split_key) and in the
# keys of an interrupted run's work (resume.log_identity), so an upgrade rebuilds, not keeps
# (docs/formats.md says what each version changed).
DATASET_VERSION = 2

# the recipe sections a dataset depends on
HASHED_SECTIONS = DATASET_SECTIONS  # the dataset's `recipe_hash`


def accumulate_hash(recipe: Recipe) -> str:
    """The hash of everything a dataset depends on (stored as the attribute `recipe_hash`)."""
    return recipe.section_hash(*HASHED_SECTIONS)


def dataset_attrs(recipe, tax, cfg, split, seqs, method, entries, dynamic, mode) -> dict:
    """The attributes of the split `split` (sequences `seqs`): taxonomy, recipe and its
    hash, odometry `entries`, the `dynamic` filters and how samples were drawn."""
    from .. import __version__

    return {
        "taxonomy": tax.name,
        "class_names": tax.names,
        "embedding_model": tax.embedding_model or "",
        "dim": tax.dim,
        "resolution_m": cfg.resolution_m,
        "split": split,
        "sequences": list(seqs),
        "recipe": recipe.dump(),
        "recipe_hash": accumulate_hash(recipe),
        "version": __version__,
        "dataset_version": DATASET_VERSION,
        "excluded": [s for s in seqs if entries.get(s, {}).get("used") == "excluded"],
        "odometry_fallback": odometry_fallback({s: entries[s] for s in seqs if s in entries}),
        # without the timing (odometry.json keeps it): a seed gives byte-identical datasets
        "odometry": {
            s: {k: v for k, v in entries[s].items() if k != "frames_per_s"}
            for s in seqs
            if s in entries
        },
        "filters": {
            "max_height_m": cfg.max_height_m,
            "height_reference": "the sensor's ground plane z = -mount_height_m (sensor frame)",
            "dynamic": {
                s: {k: v for k, v in dynamic[s].items() if k != "keep"}
                for s in seqs
                if s in dynamic
            },
        },
        "samples": {
            "poses": method,
            "past_horizon_m": cfg.past_horizon_m,
            "future_horizon_m": cfg.future_horizon_m,
            "spacing_m": cfg.spacing_m,
            "copies": cfg.augment.copies if split == "train" else 0,
            "fine_cell_m": fine_cell(cfg, mode),
            "mode": mode,
        },
    }
