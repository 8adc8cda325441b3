"""What a run of accumulate reads, checked before any work, and how it reads a log.

- `context`: the run as one `Context` (workspace, recipe, taxonomy, odometry method, splits,
  logs), once the splits asked for, the method and the logs of their sequences are checked
  (present, of the recipe's taxonomy, long enough for the horizons, all closed-set or all
  open-vocabulary).
- `check_fits`: the memory one task needs, refused with one line naming the key before any
  work or any `bev/.partial`.
- `mount_height`, `max_range`, `sweep_period`, `needs_deskew`: sensor facts a log may not
  state in its meta.json, with the estimate or default used where it does not.
- `SweepReader`: a log's sweeps with only the columns accumulate uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import BevbuildError
from ..logs import Frame, LogReader
from ..memory import available_bytes

if TYPE_CHECKING:
    from ..recipe import AccumulateConfig, Recipe
    from ..taxonomy import Taxonomy
    from ..workspace import Workspace


# ---- the run -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Logs:
    """The logs of a run: per sequence {"dim", "has_gt", "taxonomy", "frames"}, the
    sequences in split order (each once), and the mode ("counts" | "dense")."""

    metas: dict[str, dict]
    names: list[str]
    mode: str


@dataclass(frozen=True)
class Context:
    """One run of the stage, checked: its workspace, recipe and taxonomy, the odometry method,
    the splits it builds (in the order asked for) and the logs of their sequences."""

    ws: Workspace
    recipe: Recipe
    tax: Taxonomy
    method: str  # one of recipe.ODOMETRY_METHODS
    splits: tuple[str, ...]
    logs: Logs

    @property
    def cfg(self) -> AccumulateConfig:
        return self.recipe.accumulate

    @property
    def mode(self) -> str:
        """The logs' mode: "counts" (closed-set logs) or "dense" (open-vocabulary logs)."""
        return self.logs.mode

    @property
    def logs_dir(self) -> Path:
        """The logs folder as the tasks name it: absolute, since a Ray worker runs elsewhere."""
        return Path(self.ws.root).absolute() / "logs"


def context(ws, recipe, poses: str | None, splits: list[str] | None) -> Context:
    """The run of `recipe` in `ws` with odometry `poses` (default the recipe's) for `splits`
    (default all of the recipe's), checked before any work."""
    from ..taxonomy import Taxonomy

    method = poses or recipe.accumulate.poses
    split_names = check_request(recipe, method, splits)
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)
    logs = read_logs(ws, recipe, split_names, method, tax)
    return Context(ws, recipe, tax, method, tuple(split_names), logs)


def check_request(recipe, method: str, splits: list[str] | None) -> list[str]:
    """The splits to build (all of the recipe's, or those named), once the method is known."""
    from ..recipe import ODOMETRY_METHODS

    if method not in ODOMETRY_METHODS:
        methods = ", ".join(ODOMETRY_METHODS)
        raise BevbuildError(f"unknown odometry {method!r} (choose from {methods})")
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
    from .odometry import travelled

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


# ---- memory -------------------------------------------------------------------------------


def task_bytes(grid: int, depth: int, copies: int, mode: str) -> int:
    """Peak bytes of the maps one accumulate task holds for a sample of `copies` copies: it bins
    one sample at a time, every copy's x and x* (2 x copies maps of grid x grid x depth, uint16
    counts or float16 vectors) plus the working arrays of one copy (uint32 counts, or float64
    sums for open-vocabulary maps, and their temporaries)."""
    cells = grid * grid * depth
    maps = 2 * copies * cells * 2  # presents + futures, 2-byte values
    work = 3 * cells * 4 if mode == "counts" else 4 * cells * 8
    return maps + work


def check_fits(
    grid: int,
    depth: int,
    copies: int,
    mode: str,
    workers: int,
    source: str,
    available: int | None = None,
) -> int:
    """The estimate for `workers` tasks at once; BevbuildError naming `accumulate.grid_size`
    when it exceeds the available memory."""
    need = task_bytes(grid, depth, copies, mode) * max(1, workers)
    have = available_bytes() if available is None else available
    if have is not None and need > have:
        what = "classes" if mode == "counts" else "embedding dims"
        raise BevbuildError(
            f"key 'accumulate.grid_size': {grid}x{grid} cells x {depth} {what} x {copies} "
            f"copies need about {need / 1e9:.1f} GB for {max(1, workers)} worker(s), more than "
            f"the {have / 1e9:.1f} GB available (a smaller grid_size or fewer workers)",
            source,
        )
    return need


# ---- sensor facts -------------------------------------------------------------------------


def mount_height(meta: dict, first_xyz: np.ndarray | None) -> float:
    """Sensor height above the ground: meta.json's sensor.mount_height_m, else estimated from
    the first sweep as minus the 5th percentile of z within 3-20 m horizontal range."""
    value = (meta.get("sensor") or {}).get("mount_height_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 1.73
    r = np.hypot(first_xyz[:, 0], first_xyz[:, 1])
    z = first_xyz[(r > 3) & (r < 20), 2]
    return float(-np.percentile(z, 5)) if len(z) else 1.73


def sweep_period(meta: dict, timestamps: np.ndarray) -> float:
    """Seconds per sweep: the median timestamp step, else 1 / sensor.rate_hz, else 0.1."""
    steps = np.diff(timestamps)
    steps = steps[steps > 0]
    if len(steps):
        return float(np.median(steps))
    return 1.0 / float((meta.get("sensor") or {}).get("rate_hz") or 10.0)


def needs_deskew(meta: dict, setting: bool | None) -> bool:
    """The recipe's `deskew`, or (unset) whether the log says its sweeps are raw."""
    if setting is not None:
        return bool(setting)
    return (meta.get("sensor") or {}).get("motion_compensated") is False


def max_range(meta: dict, first_xyz: np.ndarray | None) -> float:
    """The sensor's range (m): meta.json's sensor.max_range_m, else the farthest point of the
    first sweep, else 80."""
    value = (meta.get("sensor") or {}).get("max_range_m")
    if value is not None:
        return float(value)
    if first_xyz is None or len(first_xyz) == 0:
        return 80.0
    return float(np.linalg.norm(first_xyz, axis=1).max())


# ---- sweeps -------------------------------------------------------------------------------


class SweepReader(LogReader):
    """`LogReader` reading only the columns accumulate uses (x, y, z, t and label or
    embedding: no instance ids, `Frame.instance` is None), on the calling thread, each
    column copied once; the same checks (a non-finite coordinate is the same error, raised
    by `LogReader`).

    `times=False` leaves the point times out too (`Frame.t` is None): odometry without
    deskewing does not use them (KISS-ICP ignores them when it does not deskew)."""

    def __init__(self, path, times: bool = True):
        super().__init__(path)
        self.times = bool(times)
        import pyarrow.parquet as pq

        # without pre-buffering (one row group is read at a time); not memory-mapped, which
        # would put the file's pages in the process's resident memory, growing with the log
        self._pf = pq.ParquetFile(self.path / "points.parquet", pre_buffer=False)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        rg = self._row_group_of.get(int(self.frame_ids[i]))
        if rg is None:
            return super().__getitem__(i)
        what = "label" if self.embedding_dim is None else "embedding"
        columns = ["x", "y", "z", "t", what] if self.times else ["x", "y", "z", what]
        table = self._pf.read_row_group(rg, columns=columns, use_threads=False)
        xyz = np.empty((table.num_rows, 3), np.float32)
        for k, c in enumerate("xyz"):
            xyz[:, k] = table.column(c).to_numpy()
        t = None
        if self.times:
            t = np.array(table.column("t").to_numpy(), np.float32)  # (owned and writable)
        if not (np.isfinite(xyz).all() and (t is None or np.isfinite(t).all())):
            return super().__getitem__(i)  # (raises the log's error)
        pose = None if np.isnan(self.poses[i]).any() else self.poses[i]
        out = Frame(int(self.frame_ids[i]), float(self.timestamps[i]), pose, xyz, t, None)
        if what == "label":
            out.label = np.array(table.column("label").to_numpy(), np.uint16)
        else:
            flat = table.column("embedding").combine_chunks().flatten().to_numpy()
            out.embedding = np.array(flat, np.float16).reshape(len(xyz), -1)
        return out
