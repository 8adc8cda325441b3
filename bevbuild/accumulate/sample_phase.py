"""Phase 2 as this process runs it: each sequence's sample windows and dynamic filter, each
split's store (its layout: per-sample arrays and attributes, created or resumed in
`resume.Partial`), its accumulation jobs (a sequence each, cut into `parts`; those not yet
in its store are `Split.todo`), and the splits published once every sequence is in."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from .augment import IDENTITY, sample_augmentations
from .bev import Grid, fine_cell
from .dynamic import fit_dynamic
from .inputs import check_length
from .jobs import AccumulateJob, SweepFilter, frame_span

# A phase-2 job reads about this many frames at most: a longer sequence is accumulated as runs
# of its samples, so that the workers finish together (each run reads its first window's
# frames again: on the paper's worlds, a few % more reading)
PART_FRAMES = 600


@dataclass
class Split:
    """One split being built: its store in `bev/.partial/` and the store's key, its jobs
    (one a sequence), the results of the parts of them whose rows are in the store (by
    `part_key`), and its summary."""

    name: str
    store: Path
    key: str
    jobs: list[AccumulateJob]
    done: dict[str, dict]
    summary: dict = field(default_factory=dict)

    @property
    def todo(self) -> list[AccumulateJob]:
        """The parts of its jobs still to accumulate."""
        return [p for j in self.jobs for p in parts(j) if part_key(p) not in self.done]

    def finished(self, name: str) -> bool:
        """Whether every part of sequence `name` is in the store."""
        return all(part_key(p) in self.done for j in self.jobs if j.name == name for p in parts(j))

    def results(self) -> dict[str, dict]:
        """{sequence: result} of its sequences in the store, their parts' results combined."""
        out = {}
        for job in self.jobs:
            got = [self.done.get(part_key(p)) for p in parts(job)]
            if all(got):
                out[job.name] = combined_results(got)
        return out


def parts(job: AccumulateJob) -> list[AccumulateJob]:
    """`job` as runs of its samples of about PART_FRAMES frames each (itself if it is no
    longer): the same rows, so the same store, whichever way it is cut."""
    from dataclasses import replace

    n = max(1, round(frame_span(job) / PART_FRAMES))
    if n == 1:
        return [job]
    cuts = np.searchsorted(job.present, job.start[0] + frame_span(job) * np.arange(1, n) / n)
    bounds = [0, *sorted({int(c) for c in cuts if 0 < c < len(job.present)}), len(job.present)]
    copies = job.augmentation.shape[1]
    return [
        replace(
            job,
            offset=job.offset + a * copies,
            present=job.present[a:b],
            start=job.start[a:b],
            end=job.end[a:b],
            augmentation=job.augmentation[a:b],
        )
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]


def part_key(job: AccumulateJob) -> str:
    """What a split's manifest records a part by: its sequence and first row."""
    return f"{job.name}@{job.offset}"


def combined_results(results: list[dict]) -> dict:
    """One sequence's result from those of its parts (`tasks.accumulate_task`'s)."""
    out = {}
    for key in results[0]:
        values = [r[key] for r in results]
        out[key] = max(values) if key.startswith("peak") else sum(values)
    return out


def sample_windows(ws, recipe, tax, names: list[str], odometry) -> tuple[dict, dict]:
    """({sequence: samples.Windows}, {sequence: dynamic filter}) of the sequences not left
    out; the filter fit on the taxonomy's classes where phase 1 did not fit it."""
    from .samples import TooShort, select_windows, travelled

    cfg = recipe.accumulate
    windows, dynamic = {}, {}
    for name in names:
        if name in odometry.excluded:
            continue
        dist = travelled(odometry.poses[name])
        check_length(name, ws.log(name), dist, cfg)
        try:
            windows[name] = select_windows(
                dist, cfg.past_horizon_m, cfg.future_horizon_m, cfg.spacing_m
            )
        except TooShort as exc:
            raise BevbuildError(f"sequence {name!r}: no frame has both horizons ({exc})") from None
        dynamic[name] = odometry.results[name]["dynamic"] or fit_dynamic(
            tax,
            None,
            enabled=cfg.filter_dynamic,
            max_per_class=recipe.thresholds.max_per_class,
            seed=recipe.seed,
        )
    return windows, dynamic


def build_splits(ws, recipe, tax, method, mode, split_names, windows, dynamic, odometry, partial):
    """Every split's store, created or resumed, and its jobs (`Split`)."""
    from .attributes import dataset_attrs

    logs = Path(ws.root).absolute() / "logs"  # paths for the tasks: a Ray worker runs elsewhere
    splits = []
    for name in split_names:
        seqs = list(recipe.splits[name])
        store = partial.store(name)
        jobs, arrays, n = split_jobs(
            name, recipe, tax, mode, logs, store, windows, dynamic, odometry
        )
        attrs = dataset_attrs(
            recipe, tax, recipe.accumulate, name, seqs, method, odometry.entries, dynamic, mode
        )
        split = open_split(name, jobs, arrays, n, attrs, recipe, tax, mode, partial)
        split.summary.update(
            path=str(ws.dataset(name)), samples=n, sequences=[s for s in seqs if s in windows]
        )
        splits.append(split)
    return splits


def split_jobs(split, recipe, tax, mode, logs: Path, store: Path, windows, dynamic, odometry):
    """(the split's jobs, its per-sample arrays, its number of samples): every sample of its
    sequences in order, `copies` rows each (the identity, then augmented copies drawn from
    the recipe's seed and the sequence's name)."""
    cfg = recipe.accumulate
    span = cfg.grid_size * cfg.resolution_m
    copies = 1 + (cfg.augment.copies if split == "train" else 0)
    grid = Grid(cfg.grid_size, cfg.resolution_m, fine_cell(cfg, mode))
    lookup = tax.label_lookup()
    query = tax.query_embedding("dynamic")
    jobs: list[AccumulateJob] = []
    offset = 0
    per: dict[str, list] = {k: [] for k in ("sequence_index", "frame", "pose")}
    per["augmentation"], per["copy"] = [], []
    for si, name in enumerate(recipe.splits[split]):
        if name not in windows:
            continue
        w, odo = windows[name], odometry.results[name]
        params = np.tile(IDENTITY, (len(w), copies, 1))
        if copies > 1:
            rng = np.random.default_rng([recipe.seed, zlib.crc32(name.encode())])
            drawn = sample_augmentations(rng, len(w) * (copies - 1), cfg.augment, span)
            params[:, 1:] = drawn.reshape(len(w), copies - 1, 6)
        n = len(w) * copies
        per["sequence_index"].append(np.full(n, si))
        per["frame"].append(np.repeat(odo["frame_ids"][w.present], copies))
        per["pose"].append(np.repeat(odometry.poses[name][w.present], copies, axis=0))
        per["augmentation"].append(params.reshape(n, 6))
        per["copy"].append(np.tile(np.arange(copies), len(w)))
        points = SweepFilter(
            mode=mode,
            mount_height=odo["mount_height_m"],
            max_height=cfg.max_height_m,
            lookup=lookup,
            keep=dynamic[name]["keep"],
            dynamic=query,
            tau=dynamic[name]["tau"] if mode == "dense" else None,
            period_s=odo["period_s"],
        )
        jobs.append(
            AccumulateJob(
                name=name,
                log=str(logs / name),
                store=str(store),
                offset=offset,
                poses=odometry.poses[name],
                present=w.present,
                start=w.start,
                end=w.end,
                augmentation=params,
                grid=grid,
                points=points,
                deskew=odo["deskew"],
                num_classes=len(tax),
            )
        )
        offset += n
    arrays = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in per.items()}
    if not per["pose"]:
        arrays["pose"] = np.zeros((0, 4, 4))
        arrays["augmentation"] = np.zeros((0, 6))
    return jobs, arrays, offset


def open_split(split, jobs, arrays, n, attrs, recipe, tax, mode, partial) -> Split:
    """The split's store, resumed if an interrupted run began it with this layout and these
    jobs, else created afresh (arrays and attributes)."""
    import zarr

    from ..dataset import create_store, write_sample_arrays

    grid = recipe.accumulate.grid_size
    store = partial.store(split)
    layout = {
        "n": n,
        "grid": grid,
        "mode": mode,
        "embedding_table": tax.embedding_table,
        "arrays": arrays,
    }
    key = partial.layout_key(layout, jobs)
    kept = partial.resume(split, key)
    if kept is None:
        create_store(
            store, n=n, grid=grid, mode=mode, embedding_table=tax.embedding_table, attrs=attrs
        )
        write_sample_arrays(store, arrays)
        partial.begin(split, key)
        kept = {}
    else:
        zarr.open_group(str(store), mode="r+").attrs.update(attrs)
    return Split(split, store, key, jobs, kept)


def finish_splits(splits: list[Split], recipe, ws, partial) -> dict[str, dict]:
    """Record each split's saturated cells and size, publish it in place of the old one;
    returns {sequence: result} in split order, resumed ones included."""
    import zarr

    per_sequence = {}
    for split in splits:
        saturated = 0
        results = split.results()
        for name in recipe.splits[split.name]:
            if name in results:
                per_sequence[name] = results[name]
                saturated += results[name]["saturated_cells"]
        zarr.open_group(str(split.store), mode="r+").attrs["saturated_cells"] = saturated
        split.summary["bytes"] = sum(
            f.stat().st_size for f in Path(split.store).rglob("*") if f.is_file()
        )
    for split in splits:  # every sequence is in: the split replaces the old one
        partial.publish(split.name, ws.dataset(split.name))
    return per_sequence
