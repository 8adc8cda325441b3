"""The accumulate stage: sensor logs -> BEV datasets `WORKSPACE/bev/<split>.zarr` (paper §3.3-3.4).

For each split of the recipe and each of its sequences: odometry (KISS-ICP, Open3D ICP or
ground truth) with its trajectory error where the log has ground truth; present frames by
distance travelled; x (past->present) and x* (past->future) accumulated in the ego frame of
the present, heading up, without points more than `max_height_m` above the ground or
sufficiently similar to `dynamic`; binned into per-cell class counts (or dense embeddings
for open-vocabulary logs); the training split augmented. Modules:

- `odometry`: poses and trajectory errors (ATE, KITTI relative errors).
- `samples`: present frames and their windows.
- `bev`: the fine world map and the binning.
- `augment`: rotation, translation, zoom and quadratic warp of point coordinates.
- `memory`: what a task needs, checked before anything is allocated.
- `pipeline`: the streaming per-sequence work, in a process pool.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import BevbuildError

if TYPE_CHECKING:
    from ..recipe import Recipe
    from ..workspace import Workspace

METHODS = ("kiss-icp", "open3d", "gt")
HASHED_SECTIONS = ("seed", "taxonomy", "embeddings", "splits", "world", "import", "accumulate")

__all__ = ["accumulate", "accumulate_hash", "METHODS"]


def accumulate_hash(recipe: Recipe) -> str:
    """The hash of everything a dataset depends on (stored as the attribute `recipe_hash`)."""
    return recipe.section_hash(*HASHED_SECTIONS)


def accumulate(
    ws: Workspace,
    recipe: Recipe,
    *,
    poses: str | None = None,
    splits: list[str] | None = None,
    workers: int | None = None,
    executor: str | None = None,
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Build `ws.dataset(split)` for every split (or those named) and write `ws.odometry`.

    Each phase is one unit of work per sequence, run by `executor` (default the recipe's:
    local, `workers` processes; or ray). What a cut-off run finished is kept under
    `WORKSPACE/bev/.partial/` (pipeline.Partial) until its splits are complete, and a rerun
    does only the rest.

    Returns {"splits": {split: {"path", "samples", "sequences", "bytes"}}, "sequences":
    {sequence: {"samples", "saturated_cells", "peak_map_entries", "peak_cached_frames",
    "seconds"}}, "odometry": {sequence: entry}, "excluded": [sequences], "resumed":
    {"odometry", "accumulate": [sequences an earlier run had finished]}, "phase_seconds":
    {"odometry", "accumulate"}, "seconds"}.
    """
    import zarr

    from ..atomic import clean_stale, write_json
    from ..dataset import create_store, write_sample_arrays
    from ..executor import resolve_settings, session
    from ..logs import LogReader
    from ..taxonomy import Taxonomy
    from . import pipeline
    from .augment import IDENTITY, sample_augmentations
    from .memory import check_fits
    from .samples import TooShort, select_windows, travelled

    t_start = time.perf_counter()
    cfg = recipe.accumulate
    method = poses or cfg.poses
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
    tax = Taxonomy.load(recipe.taxonomy, recipe.embeddings)

    # ---- the logs ----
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
            _check_length(name, path, travelled(reader.poses), cfg)
        elif not len(reader):
            _check_length(name, path, np.zeros(1), cfg)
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

    bar = _Bars(progress)
    workers, executor, ray_address = resolve_settings(cfg, workers, executor, ray_address)
    check_fits(  # before any work: a grid that cannot fit leaves no bev/.partial behind
        cfg.grid_size,
        len(tax) if mode == "counts" else tax.dim,
        1 + (cfg.augment.copies if "train" in split_names else 0),
        mode,
        1 if executor == "ray" else workers,
        recipe.source,
    )
    run = {"workers": workers, "executor": executor, "ray_address": ray_address}
    if executor == "ray":
        threads = 1  # a Ray task holds one CPU
    else:
        # one registration thread: KISS-ICP's multi-threaded reductions give poses that differ
        # by ~1e-14 from run to run; the workers run sequences in parallel instead
        threads = 1
    partial = pipeline.Partial(ws.bev)
    ws_abs = Path(ws.root).absolute()  # paths for the tasks: a Ray worker runs elsewhere

    with session(executor, workers, ray_address):  # one Ray for both phases
        # ---- phase 1: odometry and label histograms ----
        jobs = [
            {
                "name": name,
                "log": str(ws_abs / "logs" / name),
                "method": method,
                "threads": threads,
                "deskew": cfg.deskew,
                "num_classes": len(tax),
                "taxonomy": recipe.taxonomy,
                "embeddings": recipe.embeddings,
                "filter_dynamic": cfg.filter_dynamic,
                "max_per_class": recipe.thresholds.max_per_class,
                "seed": recipe.seed,
            }
            for name in names
        ]
        phases: dict[str, float] = {}
        t_phase = time.perf_counter()
        odo, todo = partial.odometry(jobs)
        resumed = {"odometry": sorted(odo), "accumulate": []}
        frames = {j["name"]: metas[j["name"]]["frames"] for j in todo}
        with bar.phase(f"odometry ({method})", frames) as cb:
            for i, r in pipeline.run_tasks(
                pipeline.odometry_task, todo, on_progress=cb, frames=frames, **run
            ):
                partial.save_odometry(todo[i], r)  # kept until the splits are complete
                odo[r["name"]] = r
        phases["odometry"] = time.perf_counter() - t_phase

        entries: dict[str, dict] = {}
        used_poses: dict[str, np.ndarray] = {}
        excluded: list[str] = []
        for name in names:
            r = odo[name]
            entry, used = _odometry_entry(r, method, cfg)
            entries[name] = entry
            if used is None:
                excluded.append(name)
            else:
                used_poses[name] = used

        # ---- samples, filters and augmentation per sequence ----
        span = cfg.grid_size * cfg.resolution_m
        windows, dynamic = {}, {}
        for name in names:
            if name in excluded:
                continue
            dist = travelled(used_poses[name])
            _check_length(name, ws.log(name), dist, cfg)
            try:
                windows[name] = select_windows(
                    dist, cfg.past_horizon_m, cfg.future_horizon_m, cfg.spacing_m
                )
            except TooShort as exc:
                raise BevbuildError(
                    f"sequence {name!r}: no frame has both horizons ({exc})"
                ) from None
            dynamic[name] = odo[name]["dynamic"] or pipeline.fit_dynamic(
                tax,
                None,
                enabled=cfg.filter_dynamic,
                max_per_class=recipe.thresholds.max_per_class,
                seed=recipe.seed,
            )

        lookup = tax.index_of(np.arange(int(tax.ids.max()) + 2))
        dataset_bytes: dict[str, int] = {}
        summary: dict[str, dict] = {}
        saturated: dict[str, int] = {}
        clean_stale(ws.bev)
        phase2: list[dict] = []
        stores: dict[str, tuple[Path, str]] = {}  # split -> (store being built, its key)
        done: dict[str, dict[str, dict]] = {}  # split -> {sequence: result} already in it
        for split in split_names:
            seqs = list(recipe.splits[split])
            copies = 1 + (cfg.augment.copies if split == "train" else 0)
            tmp = partial.store(split)
            jobs_of_split: list[dict] = []
            offset = 0
            per: dict[str, list] = {k: [] for k in ("sequence_index", "frame", "pose")}
            per["augmentation"], per["copy"] = [], []
            for si, name in enumerate(seqs):
                if name not in windows:
                    continue
                w = windows[name]
                params = np.tile(IDENTITY, (len(w), copies, 1))
                if copies > 1:
                    rng = np.random.default_rng([recipe.seed, zlib.crc32(name.encode())])
                    drawn = sample_augmentations(rng, len(w) * (copies - 1), cfg.augment, span)
                    params[:, 1:] = drawn.reshape(len(w), copies - 1, 6)
                n = len(w) * copies
                per["sequence_index"].append(np.full(n, si))
                per["frame"].append(np.repeat(odo[name]["frame_ids"][w.present], copies))
                per["pose"].append(np.repeat(used_poses[name][w.present], copies, axis=0))
                per["augmentation"].append(params.reshape(n, 6))
                per["copy"].append(np.tile(np.arange(copies), len(w)))
                jobs_of_split.append(
                    {
                        "name": name,
                        "log": str(ws_abs / "logs" / name),
                        "store": str(tmp),
                        "offset": offset,
                        "poses": used_poses[name],
                        "present": w.present,
                        "start": w.start,
                        "end": w.end,
                        "augmentation": params,
                        "grid": cfg.grid_size,
                        "resolution": cfg.resolution_m,
                        "fine": fine_cell(cfg, mode),
                        "mount_height": odo[name]["mount_height_m"],
                        "deskew": odo[name]["deskew"],
                        "period_s": odo[name]["period_s"],
                        "max_height": cfg.max_height_m,
                        "mode": mode,
                        "num_classes": len(tax),
                        "lookup": lookup,
                        "keep": dynamic[name]["keep"],
                        "dynamic": tax.query_embedding("dynamic"),
                        "tau": dynamic[name]["tau"] if mode == "dense" else None,
                    }
                )
                offset += n
            arrays = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in per.items()}
            if not per["pose"]:
                arrays["pose"] = np.zeros((0, 4, 4))
                arrays["augmentation"] = np.zeros((0, 6))
            attrs = _attrs(recipe, tax, cfg, split, seqs, method, entries, dynamic, mode)
            layout = {
                "n": offset,
                "grid": cfg.grid_size,
                "mode": mode,
                "embedding_table": tax.embedding_table,
                "arrays": arrays,
            }
            key = partial.layout_key(layout, jobs_of_split)
            kept = partial.resume(split, key)
            if kept is None:
                create_store(
                    tmp,
                    n=offset,
                    grid=cfg.grid_size,
                    mode=mode,
                    embedding_table=tax.embedding_table,
                    attrs=attrs,
                )
                write_sample_arrays(tmp, arrays)
                partial.begin(split, key)
                kept = {}
            else:
                zarr.open_group(str(tmp), mode="r+").attrs.update(attrs)
            done[split] = kept
            resumed["accumulate"] += [j["name"] for j in jobs_of_split if j["name"] in kept]
            phase2 += [j for j in jobs_of_split if j["name"] not in kept]
            stores[split] = (tmp, key)
            summary[split] = {
                "path": str(ws.dataset(split)),
                "samples": offset,
                "sequences": [s for s in seqs if s in windows],
            }

        frames = {j["name"]: metas[j["name"]]["frames"] for j in phase2}
        t_phase = time.perf_counter()
        with bar.phase("accumulate", frames) as cb:
            for i, res in pipeline.run_tasks(
                pipeline.accumulate_task, phase2, on_progress=cb, frames=frames, **run
            ):
                # the task has written every row of its sequence: now it is in the split
                split = next(s for s, (p, _) in stores.items() if str(p) == phase2[i]["store"])
                done[split][res["name"]] = {k: v for k, v in res.items() if k != "name"}
                partial.add(split, stores[split][1], done[split])
        phases["accumulate"] = time.perf_counter() - t_phase
        per_sequence = {}
        for split, (tmp, _) in stores.items():
            for name in recipe.splits[split]:  # in split order, resumed ones included
                if name in done[split]:
                    res = done[split][name]
                    per_sequence[name] = res
                    saturated[split] = saturated.get(split, 0) + res["saturated_cells"]
            group = zarr.open_group(str(tmp), mode="r+")
            group.attrs["saturated_cells"] = saturated.get(split, 0)
            dataset_bytes[split] = sum(
                f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file()
            )
            summary[split]["bytes"] = dataset_bytes[split]
        for split in stores:  # every sequence is in: the split replaces the old one
            partial.publish(split, ws.dataset(split))

    # ---- odometry report and the resolved recipe ----
    merged = {}
    if ws.odometry.is_file():
        try:
            merged = json.loads(ws.odometry.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            merged = {}
    merged.update(entries)
    write_json(ws.odometry, merged)
    recipe.write_resolved(ws.bev)
    partial.finish(names)
    result = {
        "splits": summary,
        "sequences": per_sequence,
        "odometry": entries,
        "excluded": excluded,
        "resumed": resumed,
        "phase_seconds": phases,
        "seconds": time.perf_counter() - t_start,
    }
    if progress:
        print_tables(result)
    warn_fallback(entries)
    return result


# ---- helpers -------------------------------------------------------------------------------


def fine_cell(cfg, mode: str) -> float:
    """The fine map's cell: resolution / fine_factor; the BEV cell itself for open-vocabulary
    logs, whose entries each carry a D-vector."""
    return cfg.resolution_m / (cfg.fine_factor if mode == "counts" else 1)


def _check_length(name: str, path: Path, dist: np.ndarray, cfg) -> None:
    need = cfg.past_horizon_m + cfg.future_horizon_m
    total = float(dist[-1]) if len(dist) else 0.0
    if total < need - 1e-9:
        raise BevbuildError(
            f"sequence {name!r} travels {total:.1f} m, {need - total:.1f} m short of the "
            f"{need:g} m its horizons need (past {cfg.past_horizon_m:g} m + future "
            f"{cfg.future_horizon_m:g} m)",
            path,
        )


def _finite(value):
    return None if value is None or not math.isfinite(value) else float(value)


def _odometry_entry(r: dict, method: str, cfg) -> tuple[dict, np.ndarray | None]:
    """The odometry.json entry of one sequence and the poses to accumulate with (None: left
    out)."""
    from .samples import travelled

    errors = r["errors"] or {}
    entry = {
        "ate_rmse_m": _finite(errors.get("ate_rmse_m")),
        "rel_translation_pct": _finite(errors.get("rel_translation_pct")),
        "rel_rotation_deg_per_100m": _finite(errors.get("rel_rotation_deg_per_100m")),
        "method": method,
        "frames": int(r["frames"]),
        "frames_per_s": r["frames"] / r["seconds"] if method != "gt" and r["seconds"] else None,
        "flagged": False,
        "used": method,
    }
    poses = r["gt"] if method == "gt" else r["estimate"]
    rel = entry["rel_translation_pct"]
    if method != "gt" and rel is not None and rel > cfg.max_rel_translation_pct:
        entry["flagged"] = True
        if cfg.on_bad_odometry == "gt":
            entry["used"], poses = "gt", r["gt"]
        else:
            entry["used"], poses = "excluded", None
    entry["path_length_m"] = (
        float(travelled(poses)[-1]) if poses is not None and len(poses) else None
    )
    return entry, poses


def odometry_fallback(entries: dict[str, dict]) -> list[str]:
    """Sorted names of the sequences whose estimated poses were flagged and replaced by the
    log's ground truth (`on_bad_odometry = "gt"`)."""
    return sorted(n for n, e in entries.items() if e["method"] != "gt" and e["used"] == "gt")


def warn_fallback(entries: dict[str, dict]) -> None:
    """Say on stderr, whatever the progress setting, which sequences fell back to ground truth:
    a dataset built from them was not built by the pipeline's odometry."""
    names = odometry_fallback(entries)
    if not names:
        return
    from ..progress import warn

    worst = ", ".join(f"{n} ({entries[n]['rel_translation_pct']:.2f} %)" for n in names)
    warn(
        f"odometry fell back to ground-truth poses for {len(names)} sequence(s): {worst}; the"
        " datasets record them in attribute `odometry_fallback`",
        colour="red",
    )


def _attrs(recipe, tax, cfg, split, seqs, method, entries, dynamic, mode) -> dict:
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


class _Bars:
    """Progress bars per phase (frames of every sequence), or nothing."""

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def phase(self, title: str, frames: dict[str, int]):
        import contextlib

        if not self.enabled:
            return contextlib.nullcontext(None)

        @contextlib.contextmanager
        def run():
            from ..progress import progress

            with progress() as bar:
                task = bar.add_task(title, total=sum(frames.values()))
                yield lambda name, n: bar.advance(task, n)

        return run()


def print_tables(result: dict) -> None:
    from rich.table import Table

    from ..progress import console as results_console

    console = results_console()  # piped output gets room for the whole table

    def fmt(v, spec=".3f"):
        return "—" if v is None else format(v, spec)

    methods = sorted({e["method"] for e in result["odometry"].values()})
    table = Table(title=f"odometry: {', '.join(methods)} (errors against ground truth)")
    table.add_column("sequence", no_wrap=True)
    table.add_column("poses used", no_wrap=True)
    for col in ("frames", "path m", "ATE m", "trans %", "rot °/100m", "fps"):
        table.add_column(col, justify="right", no_wrap=True)
    for name, e in result["odometry"].items():
        used = f"[red]{e['used']}[/] (flagged)" if e["flagged"] else e["used"]
        table.add_row(
            name,
            used,
            str(e["frames"]),
            fmt(e["path_length_m"], ".0f"),
            fmt(e["ate_rmse_m"], ".2f"),
            fmt(e["rel_translation_pct"], ".2f"),
            fmt(e["rel_rotation_deg_per_100m"], ".2f"),
            fmt(e["frames_per_s"], ".0f"),
        )
    console.print(table)
    table = Table(title=f"datasets ({result['seconds']:.1f} s)")
    for col in ("split", "sequences", "samples", "MB", "path"):
        table.add_column(col, justify="right" if col in ("samples", "MB") else "left")
    for split, s in result["splits"].items():
        table.add_row(
            split,
            ", ".join(s["sequences"]) or "—",
            str(s["samples"]),
            f"{s['bytes'] / 1e6:.1f}",
            s["path"],
        )
    console.print(table)
    resumed = result.get("resumed") or {}
    if resumed.get("odometry") or resumed.get("accumulate"):
        console.print(
            f"kept from the run that was cut off: odometry of {len(resumed['odometry'])}, "
            f"accumulation of {len(resumed['accumulate'])} sequence(s)"
        )
