"""Phase 2 as this process runs it: each sequence's sample windows and dynamic filter, as soon
as its odometry is in; its rows of each split it is in, staged in a store of their own
(`Staged`, created or resumed in `resume.Partial`) by jobs that are runs of its samples
(`parts`); and each split assembled from its sequences' rows and published once every
sequence is in. A sequence's rows depend on its own job alone, not on where they land in
its split, so they are accumulated before the other sequences of the split have poses, and
kept by a rerun whatever happened to the others."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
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
class Staged:
    """One sequence's rows of one split, in a store of their own (rows from 0): its job, its
    per-sample arrays, the store's key, the results of the parts written (by `part_key`),
    and whether an earlier run had written them all."""

    split: str
    job: AccumulateJob
    arrays: dict[str, np.ndarray]
    key: str
    done: dict[str, dict]
    resumed: bool = False

    @property
    def rows(self) -> int:
        return len(self.arrays["copy"])

    @property
    def todo(self) -> list[AccumulateJob]:
        """The parts of its job still to accumulate."""
        return [p for p in parts(self.job) if part_key(p) not in self.done]

    def result(self) -> dict:
        """The sequence's result (`tasks.accumulate_task`'s), its parts' combined."""
        return combined_results([self.done[part_key(p)] for p in parts(self.job)])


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
    """What a sequence's manifest records a part by: its sequence and first row."""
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


def sequence_job(split, name, recipe, tax, mode, logs: Path, store: Path, w, dynamic, odometry):
    """(the accumulation job of sequence `name`'s rows of `split`, from row 0 of `store`; their
    per-sample arrays): every sample of its windows `w`, `copies` rows each (the identity,
    then augmented copies drawn from the recipe's seed and the sequence's name)."""
    cfg = recipe.accumulate
    span = cfg.grid_size * cfg.resolution_m
    copies = 1 + (cfg.augment.copies if split == "train" else 0)
    odo = odometry.results[name]
    params = np.tile(IDENTITY, (len(w), copies, 1))
    if copies > 1:
        rng = np.random.default_rng([recipe.seed, zlib.crc32(name.encode())])
        drawn = sample_augmentations(rng, len(w) * (copies - 1), cfg.augment, span)
        params[:, 1:] = drawn.reshape(len(w), copies - 1, 6)
    n = len(w) * copies
    arrays = {
        "sequence_index": np.full(n, list(recipe.splits[split]).index(name)),
        "frame": np.repeat(odo["frame_ids"][w.present], copies),
        "pose": np.repeat(odometry.poses[name][w.present], copies, axis=0),
        "augmentation": params.reshape(n, 6),
        "copy": np.tile(np.arange(copies), len(w)),
    }
    points = SweepFilter(
        mode=mode,
        mount_height=odo["mount_height_m"],
        max_height=cfg.max_height_m,
        lookup=tax.label_lookup(),
        keep=dynamic["keep"],
        dynamic=tax.query_embedding("dynamic"),
        tau=dynamic["tau"] if mode == "dense" else None,
        period_s=odo["period_s"],
    )
    job = AccumulateJob(
        name=name,
        log=str(logs / name),
        store=str(store),
        offset=0,
        poses=odometry.poses[name],
        present=w.present,
        start=w.start,
        end=w.end,
        augmentation=params,
        grid=Grid(cfg.grid_size, cfg.resolution_m, fine_cell(cfg, mode)),
        points=points,
        deskew=odo["deskew"],
        num_classes=len(tax),
    )
    return job, arrays


def stage_sequence(ws, split, name, recipe, tax, mode, windows, dynamic, odometry, partial):
    """Sequence `name`'s rows of `split`: their store, resumed if an interrupted run began it
    for this same job, else created afresh (`Staged`)."""
    from ..dataset import create_store

    logs = Path(ws.root).absolute() / "logs"  # paths for the tasks: a Ray worker runs elsewhere
    store = partial.sequence_store(split, name)
    job, arrays = sequence_job(
        split, name, recipe, tax, mode, logs, store, windows[name], dynamic[name], odometry
    )
    grid = recipe.accumulate.grid_size
    layout = {"grid": grid, "mode": mode, "embedding_table": tax.embedding_table, "arrays": arrays}
    key = partial.sequence_key(layout, job)
    done = partial.resume_sequence(split, name, key)
    staged = Staged(split, job, arrays, key, done or {})
    if done is None:
        n = staged.rows
        create_store(
            store, n=n, grid=grid, mode=mode, embedding_table=tax.embedding_table, attrs={}
        )
        partial.begin_sequence(split, name, key)
    staged.resumed = not staged.todo
    return staged


def finish_splits(ws, recipe, tax, method, mode, split_names, staged, odometry, dynamic, partial):
    """Assemble every split from its sequences' rows (`staged`: {(split, sequence): Staged}),
    in the recipe's order, with its per-sample arrays, attributes, saturated cells; then
    publish each in place of the old one. Returns ({split: summary}, {sequence: result})."""
    from .attributes import dataset_attrs

    summaries, per_sequence = {}, {}
    for split in split_names:
        seqs = list(recipe.splits[split])
        parts_in = [staged[(split, s)] for s in seqs if (split, s) in staged]
        results = {st.job.name: st.result() for st in parts_in}
        per_sequence.update(results)
        attrs = dataset_attrs(
            recipe, tax, recipe.accumulate, split, seqs, method, odometry.entries, dynamic, mode
        )
        attrs["saturated_cells"] = sum(r["saturated_cells"] for r in results.values())
        names = list(parts_in[0].arrays) if parts_in else []
        arrays = {k: np.concatenate([st.arrays[k] for st in parts_in]) for k in names}
        store = partial.assemble(
            split,
            [(Path(st.job.store), st.rows) for st in parts_in],
            grid=recipe.accumulate.grid_size,
            mode=mode,
            embedding_table=tax.embedding_table,
            attrs=attrs,
            arrays=arrays,
        )
        summaries[split] = {
            "path": str(ws.dataset(split)),
            "samples": sum(st.rows for st in parts_in),
            "sequences": [st.job.name for st in parts_in],
            "bytes": sum(f.stat().st_size for f in store.rglob("*") if f.is_file()),
        }
    for split in split_names:  # every sequence is in: the split replaces the old one
        partial.publish(split, ws.dataset(split))
    return summaries, per_sequence
