"""What a run of accumulate reads, checked before any work: the splits asked for, the
odometry method, and the logs of their sequences (present, of the recipe's taxonomy, long
enough for the horizons, all closed-set or all open-vocabulary)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from .jobs import METHODS


@dataclass(frozen=True)
class Logs:
    """The logs of a run: per sequence {"dim", "has_gt", "taxonomy", "frames"}, the
    sequences in split order (each once), and the mode ("counts" | "dense")."""

    metas: dict[str, dict]
    names: list[str]
    mode: str


def check_request(recipe, method: str, splits: list[str] | None) -> list[str]:
    """The splits to build (all of the recipe's, or those named), once the method is known."""
    if method not in METHODS:
        raise BevbuildError(f"unknown odometry {method!r} (choose from {', '.join(METHODS)})")
    if not recipe.splits:
        raise BevbuildError(
            "the recipe names no splits ([splits] split = [sequences])", recipe.source
        )
    split_names = list(recipe.splits) if not splits else list(splits)
    for split in split_names:
        if split not in recipe.splits:
            raise BevbuildError(
                f"no split {split!r} in the recipe (it has {', '.join(recipe.splits)})",
                recipe.source,
            )
    return split_names


def read_logs(ws, recipe, split_names: list[str], method: str, tax) -> Logs:
    """The logs of every sequence of `split_names`, checked."""
    from ..logs import LogReader
    from .samples import travelled

    cfg = recipe.accumulate
    if not ws.logs.is_dir():
        raise BevbuildError("no logs folder; run `bevbuild generate-world` first", ws.logs)
    order: list[tuple[str, str]] = [(s, q) for s in split_names for q in recipe.splits[s]]
    metas: dict[str, dict] = {}
    for split, name in order:
        path = ws.log(name)
        if not (path / "meta.json").is_file():
            raise BevbuildError(
                f"no log of sequence {name!r} (split {split!r}); run `bevbuild generate-world`",
                path,
            )
        reader = LogReader(path)
        metas[name] = {
            "dim": reader.embedding_dim,
            "has_gt": reader.has_poses,
            "taxonomy": reader.taxonomy,
            "frames": len(reader),
        }
        if reader.embedding_dim is None and reader.taxonomy != tax.name:
            raise BevbuildError(
                f"log labels are taxonomy {reader.taxonomy!r}, the recipe's is {tax.name!r}", path
            )
        if method == "gt" and not reader.has_poses:
            raise BevbuildError("log has no ground-truth poses; use --poses kiss-icp", path)
        if reader.has_poses and len(reader):
            check_length(name, path, travelled(reader.poses), cfg)
        elif not len(reader):
            check_length(name, path, np.zeros(1), cfg)
    dims = {m["dim"] for m in metas.values()}
    if len(dims) > 1:
        raise BevbuildError("the splits mix closed-set and open-vocabulary logs", ws.logs)
    mode = "counts" if dims == {None} else "dense"
    if mode == "dense" and dims != {tax.dim}:
        raise BevbuildError(
            f"log embeddings are {dims.pop()}-d, the taxonomy's {tax.embedding_model} is "
            f"{tax.dim}-d",
            ws.logs,
        )
    if tax.ids.max() >= 1 << 10:
        raise BevbuildError("taxonomy ids must be below 1024", tax.path)
    names = list(dict.fromkeys(name for _, name in order))
    return Logs(metas, names, mode)


def check_length(name: str, path: Path, dist: np.ndarray, cfg) -> None:
    """A sequence travels (`dist`: cumulative metres) at least its horizons' sum."""
    need = cfg.past_horizon_m + cfg.future_horizon_m
    total = float(dist[-1]) if len(dist) else 0.0
    if total < need - 1e-9:
        raise BevbuildError(
            f"sequence {name!r} travels {total:.1f} m, {need - total:.1f} m short of the "
            f"{need:g} m its horizons need (past {cfg.past_horizon_m:g} m + future "
            f"{cfg.future_horizon_m:g} m)",
            path,
        )
