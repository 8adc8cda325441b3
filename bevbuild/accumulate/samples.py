"""Phase 2, the samples: present frames chosen by distance travelled, each sequence's rows of
each split it is in, the jobs that accumulate them, and the splits assembled from them.

Present frames follow the prior work's sample selection. A present frame p needs at least
`past` metres of travel before it and `future` metres after it; consecutive presents are at
least `spacing` metres of travel apart, the first one as early as allowed. The past window of
p starts at the last frame at least `past` metres before it, the future window ends at the
first frame at least `future` metres after it: x = frames [start, p], x* = frames [start, end].

A sequence's rows of a split are staged in a store of their own (`Staged`, created or resumed
in `resume.Partial`) by jobs that are runs of its samples (`parts` of its `AccumulateJob`, run
by `work.accumulate_task`). They depend on the sequence's own job alone, not on where they land
in its split, so they are accumulated before the other sequences of the split have poses, and
kept by a rerun whatever happened to the others. Each split is assembled from its sequences'
rows and published once every sequence is in (`finish_splits`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from .augment import IDENTITY, sample_augmentations
from .bev import Grid, fine_cell
from .inputs import check_length
from .odometry import travelled
from .sweeps import SweepFilter, fit_dynamic

# A phase-2 job reads about this many frames at most: a longer sequence is accumulated as runs
# of its samples, so that the workers finish together (each run reads its first window's
# frames again)
PART_FRAMES = 600


# ---- present frames ------------------------------------------------------------------------


@dataclass(frozen=True)
class Windows:
    """A sequence's samples: each one's present frame and the bounds of its two windows."""

    present: np.ndarray  # (S,) frame indices (positions in the log, not frame ids)
    start: np.ndarray  # (S,) first frame of the past window
    end: np.ndarray  # (S,) last frame of the future window

    def __len__(self) -> int:
        return len(self.present)


class TooShort(Exception):
    """No frame of a sequence has both horizons: it travels `length` m of the `needed`."""

    def __init__(self, length: float, needed: float):
        self.length, self.needed = length, needed
        super().__init__(f"travels {length:.1f} m, {needed - length:.1f} m short of {needed:.1f} m")


def select_windows(dist: np.ndarray, past: float, future: float, spacing: float) -> Windows:
    """The sample windows of a sequence with cumulative travel `dist`; raises TooShort."""
    total = float(dist[-1]) if len(dist) else 0.0
    eps = 1e-9
    # candidate presents: enough travel before and after
    ok = (dist - dist[0] >= past - eps) & (total - dist >= future - eps) if len(dist) else dist > 0
    candidates = np.flatnonzero(ok)
    if len(candidates) == 0:
        raise TooShort(total, past + future)
    picked = []
    last = -np.inf
    # a Python loop over candidate frames (not points): spacing is a running condition
    for p in candidates:
        if dist[p] - last >= spacing - eps:
            picked.append(p)
            last = dist[p]
    present = np.asarray(picked, dtype=np.int64)
    start = np.searchsorted(dist, dist[present] - past + eps, side="right") - 1
    end = np.searchsorted(dist, dist[present] + future - eps, side="left")
    return Windows(present, np.clip(start, 0, None), np.clip(end, None, len(dist) - 1))


# ---- the jobs -----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, eq=False)
class AccumulateJob:
    """Phase 2 of one sequence's rows of a split (all, or a run of them: `parts`): accumulate
    its samples and write them into the sequence's store from row `offset` on."""

    name: str  # the sequence
    log: str  # the log's folder
    store: str  # the sequence's store of its rows of the split (resume.Partial)
    offset: int  # the job's first row in the store
    poses: np.ndarray  # (N, 4, 4) the poses accumulated with
    present: np.ndarray  # (S,) each sample's present frame
    start: np.ndarray  # (S,) each sample's first past frame
    end: np.ndarray  # (S,) each sample's last future frame
    augmentation: np.ndarray  # (S, copies, 6) each copy's augmentation (augment.py)
    grid: Grid  # the BEV grid and the fine map's cell
    points: SweepFilter  # which points of each sweep are accumulated
    deskew: bool  # whether sweeps are deskewed by the motion to the next pose
    num_classes: int  # the taxonomy's classes (the depth of a counts map)


def frame_span(job: AccumulateJob) -> int:
    """The frames `work.accumulate_task` reads for `job`: its first sample's first past
    frame to its last sample's last future frame (what its progress reports add up to)."""
    return int(job.end[-1]) - int(job.start[0]) + 1 if len(job.present) else 0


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
        """The sequence's result (`work.accumulate_task`'s), its parts' combined."""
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
    """One sequence's result from those of its parts (`work.accumulate_task`'s)."""
    out = {}
    for key in results[0]:
        values = [r[key] for r in results]
        out[key] = max(values) if key.startswith("peak") else sum(values)
    return out


# ---- the stage's rows ---------------------------------------------------------------------


def sample_windows(ctx, name: str, odometry) -> tuple[Windows, dict] | None:
    """(the sample windows, the dynamic filter) of sequence `name` of the run `ctx`
    (`inputs.Context`) once its odometry is decided; None where it is left out. The filter is
    fit on the taxonomy's classes where phase 1 did not fit it."""
    if name in odometry.excluded:
        return None
    recipe, cfg = ctx.recipe, ctx.cfg
    dist = travelled(odometry.poses[name])
    check_length(name, ctx.ws.log(name), dist, cfg)
    try:
        windows = select_windows(dist, cfg.past_horizon_m, cfg.future_horizon_m, cfg.spacing_m)
    except TooShort as exc:
        raise BevbuildError(f"sequence {name!r}: no frame has both horizons ({exc})") from None
    dynamic = odometry.results[name]["dynamic"] or fit_dynamic(
        ctx.tax,
        None,
        enabled=cfg.filter_dynamic,
        max_per_class=recipe.thresholds.max_per_class,
        seed=recipe.seed,
    )
    return windows, dynamic


def sequence_job(ctx, split: str, name: str, store: Path, w: Windows, dynamic: dict, odometry):
    """(the accumulation job of sequence `name`'s rows of `split`, from row 0 of `store`; their
    per-sample arrays): every sample of its windows `w`, `copies` rows each (the identity,
    then augmented copies drawn from the recipe's seed and the sequence's name)."""
    recipe, cfg, tax, mode = ctx.recipe, ctx.cfg, ctx.tax, ctx.mode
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
        log=str(ctx.logs_dir / name),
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


def stage_sequence(
    ctx, partial, split: str, name: str, w: Windows, dynamic: dict, odometry
) -> Staged:
    """Sequence `name`'s rows of `split`: their store, resumed if an interrupted run began it
    for this same job, else created afresh (`Staged`)."""
    from ..dataset import create_store

    tax, mode = ctx.tax, ctx.mode
    store = partial.sequence_store(split, name)
    job, arrays = sequence_job(ctx, split, name, store, w, dynamic, odometry)
    grid = ctx.cfg.grid_size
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


def finish_splits(ctx, partial, staged: dict, odometry, dynamic: dict) -> tuple[dict, dict]:
    """Assemble every split of the run `ctx` from its sequences' rows (`staged`: {(split,
    sequence): Staged}), in the recipe's order, with its per-sample arrays, attributes,
    saturated cells; then publish each in place of the old one. Returns ({split: summary},
    {sequence: result})."""
    from .attributes import dataset_attrs

    ws, recipe, tax, mode = ctx.ws, ctx.recipe, ctx.tax, ctx.mode
    summaries, per_sequence = {}, {}
    for split in ctx.splits:
        seqs = list(recipe.splits[split])
        parts_in = [staged[(split, s)] for s in seqs if (split, s) in staged]
        results = {st.job.name: st.result() for st in parts_in}
        per_sequence.update(results)
        attrs = dataset_attrs(
            recipe, tax, ctx.cfg, split, seqs, ctx.method, odometry.entries, dynamic, mode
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
    for split in ctx.splits:  # every sequence is in: the split replaces the old one
        partial.publish(split, ws.dataset(split))
    return summaries, per_sequence
