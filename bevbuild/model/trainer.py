"""The training loop: fit a config's HVAE to a dataset into a model folder (`fit`).

AdamW with a linear learning-rate warm-up, an EMA of the weights (used for sampling),
gradient-norm clipping, and updates skipped when the gradient norm is not finite or at least
the skip threshold (VDVAE's guard; the skip rate is logged, since a threshold below the
typical gradient norm stalls training for good). CUDA when present, with bf16 autocast.

A run writes into `models/.<name>.partial/` and renames that over `models/<name>/` when it has
finished (checkpoint.py), so an old model stays usable until a new one is complete.

Resuming continues exactly: the data order and the latents' noise are functions of (seed,
step) and the RNG states are restored, so on a CPU with a fixed seed the losses after
`--resume` equal those of an uninterrupted run. Under torchrun every process runs this loop
on its slice of each batch (ddp.py).

Read from the top: what a run is given (`TrainOptions`) and keeps (`Run`, `Trainee`,
`TrainState`); `fit`, the run in order; its start (staging, checkpoint, model) and end (the
save); the loop and its step; then what the step uses: the warm-ups, the EMA, when to stop,
the randomness, and the log with its progress line.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..atomic import remove, replace_dir, write_json, write_text
from ..errors import BevbuildError
from .checkpoint import (
    CHECKPOINT_FORMAT,
    check_resumable,
    checkpoint_path,
    load_checkpoint,
    load_weights,
    model_record,
    resumable,
    save_checkpoint,
    staging_dir,
    state_hash,
)
from .config import ModelConfig
from .data import StepBatches, dataset_class_weights, dataset_summary, step_loader
from .ddp import (
    Processes,
    agree,
    distributed_objective,
    launched_processes,
    process_device,
    process_group,
    same_start,
    wait_for_all,
)
from .device import autocast, flush_denormals, training_memory_format, use_cpu_threads
from .vdvae import HVAE, BatchNoise

# --- what a run is given and what it keeps ----------------------------------------------


@dataclass(frozen=True)
class TrainOptions:
    """How one run goes (the recipe's `[train]`, the CLI's flags) and what it records beside
    the model; the model and its optimisation are the ModelConfig's. Neither `steps` nor
    `minutes`: the config's `iterations` steps."""

    seed: int = 0  # the weights, the data order and every step's latent noise
    steps: int | None = None  # the total step count to reach (a resumed run goes on towards it)
    minutes: float | None = None  # this run's wall-time budget
    resume: bool = False  # go on from an unfinished run's checkpoint, else the model's own
    progress: bool = True  # a progress bar (rank 0 only)
    workers: int = 0  # DataLoader processes, one thread each
    checkpoint_every: int = 200  # steps between checkpoints (also saved at the end, on Ctrl-C)
    log_every: int = 10  # steps between log flushes and progress updates
    device: str = "auto"  # "auto": CUDA when present (cuda:LOCAL_RANK under torchrun)
    dataset_info: dict | None = None  # where the data came from, for model.json's `dataset`
    recipe: object = None  # the Recipe written next to the model as recipe.toml (None: none)


@dataclass(frozen=True)
class Run:
    """One run's fixed context, shared by its start, its steps and its saves: the config and
    options, this process's place and device, the data and where the run writes."""

    model_dir: Path  # replaced by `work` when the run has finished
    work: Path  # the staging folder it writes into (checkpoint.staging_dir)
    cfg: ModelConfig
    options: TrainOptions
    procs: Processes
    dev: torch.device
    dataset: object  # BevDataset's interface
    info: dict  # what the checkpoint and model.json record of the data (dataset_summary)

    @property
    def seed(self) -> int:
        return self.options.seed

    @property
    def steps(self) -> int | None:
        """The step count to reach: the options', else the config's `iterations` when they
        give neither steps nor minutes (None: only the time budget stops the run)."""
        o = self.options
        return self.cfg.iterations if o.steps is None and o.minutes is None else o.steps

    @property
    def limit(self) -> dict:
        """What this run trained to, as model.json records it."""
        return {"steps": self.steps, "minutes": self.options.minutes}

    @property
    def log_path(self) -> Path:
        return self.work / "log.jsonl"


class Trainee(NamedTuple):
    """What a run trains: the model, the EMA of its weights (what sampling uses) and AdamW."""

    model: HVAE
    ema: HVAE
    opt: torch.optim.Optimizer


@dataclass
class TrainState:
    """Where training is: what a checkpoint records and a resume restores (and, for this run
    alone, the step last saved)."""

    step: int = 0  # completed steps
    skipped: int = 0  # skipped updates so far
    elapsed_s: float = 0.0  # training wall time over all runs
    last: dict = field(default_factory=dict)  # the last step's log record
    saved_at: int = -1  # the step last saved (-1: none in this run's folder)


# --- the run ----------------------------------------------------------------------------


def fit(
    model_dir: str | Path, cfg: ModelConfig, dataset, options: TrainOptions = TrainOptions()
) -> Path:
    """Train `cfg` on `dataset` (BevDataset's interface) into `model_dir` as `options` say.

    Under torchrun every process calls this: it joins the process group (or uses the
    caller's), trains its slice of each global batch of `cfg.batch_size` under DDP, and rank
    0 alone writes `model_dir`."""
    procs = launched_processes()
    if cfg.batch_size % procs.world:
        raise BevbuildError(
            f"the batch size {cfg.batch_size} is the global batch and must be a multiple of"
            f" the {procs.world} processes (WORLD_SIZE); set [train] batch_size"
        )
    dev = process_device(procs, options.device)
    model_dir = Path(model_dir)
    with process_group(procs, dev):
        work, source = _staging(model_dir, procs, options.resume)
        info = dataset_summary(dataset, options.dataset_info)
        run = Run(model_dir, work, cfg, options, procs, dev, dataset, info)
        ckpt = _resume_from(run, source)

        flush_denormals()
        seed_all(options.seed)
        trainee = _build(cfg, dataset, dev, fresh=ckpt is None)
        state = TrainState() if ckpt is None else _restore(ckpt, source, trainee)
        if procs.main:
            _start_log(run.log_path, source, state.step)
            if options.recipe is not None:
                options.recipe.write_resolved(work)
        state.saved_at = ckpt["step"] if ckpt is not None else -1

        _train_steps(run, trainee, state)
        if state.saved_at != state.step or not checkpoint_path(work).exists():  # (writes: rank 0)
            _save(run, trainee, state)
        if procs.main:  # complete: the new model replaces the old one in one rename
            replace_dir(work, model_dir)
        wait_for_all(procs, dev)  # every process returns once rank 0's files are complete
    return model_dir


# --- its start --------------------------------------------------------------------------


def _staging(model_dir: Path, procs: Processes, resume: bool) -> tuple[Path, Path | None]:
    """The staging folder this run writes into (checkpoint.py) and the checkpoint it goes on
    from (None: a fresh run). Until the end the old model stays whole."""
    work = staging_dir(model_dir)
    source = resumable(model_dir) if resume else None
    if resume and source is None and procs.main:  # said, not refused: a requeued job starts so
        print(f"warning: {model_dir}: no checkpoint to resume from; training from step 0",
              file=sys.stderr)  # fmt: skip
    if procs.main:
        if source is None or source.parent != work:
            remove(work)  # a fresh run, or one going on from the finished model
        work.mkdir(parents=True, exist_ok=True)
    return work, source


def _resume_from(run: Run, source: Path | None) -> dict | None:
    """The checkpoint at `source`, checked against this run's config and data (None: a
    fresh run); every process has read it before rank 0 writes anything."""
    ckpt = None
    if source is not None:
        ckpt = load_checkpoint(source)
        check_resumable(ckpt, run.cfg.to_dict(), run.info, source)
    at = ckpt["step"] if ckpt is not None else 0
    same_start(run.procs, at, source or checkpoint_path(run.work))
    return ckpt


def _build(cfg: ModelConfig, dataset, dev: torch.device, fresh: bool) -> Trainee:
    """The model (its weights drawn from torch's seeded RNG) in the training memory format,
    its EMA copy and AdamW."""
    table = dataset.embedding_table if dataset.mode == "counts" else None
    model = HVAE(cfg, table).to(dev, memory_format=training_memory_format(dev))
    if model.class_weights is not None and fresh:  # a resume restores them
        model.class_weights.copy_(dataset_class_weights(dataset, cfg.class_balance))
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(
        model.parameters(),
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        betas=cfg.adam_betas,
        fused=True,  # one kernel a tensor, also on the CPU
    )
    return Trainee(model, ema, opt)


def _restore(ckpt: dict, source: Path, trainee: Trainee) -> TrainState:
    """Weights, EMA, optimizer and RNG states from the checkpoint; where training was."""
    load_weights(trainee.model, ckpt["model"], source, "checkpoint's weights")
    load_weights(trainee.ema, ckpt["ema"], source, "checkpoint's EMA weights")
    try:
        trainee.opt.load_state_dict(ckpt["optimizer"])
        set_rng_state(ckpt["rng"])
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        reason = f"damaged checkpoint: optimizer or RNG state ({exc})"
        raise BevbuildError(reason, source) from None
    return TrainState(ckpt["step"], ckpt["skipped"], ckpt["elapsed_s"], ckpt.get("last", {}))


def _start_log(log_path: Path, source: Path | None, step: int) -> None:
    """A fresh run's empty log.jsonl, or a resumed one's records up to its checkpoint."""
    if source is None:
        log_path.touch()
        return
    records = read_log(source.parent / "log.jsonl", step)
    write_text(log_path, "".join(json.dumps(r) + "\n" for r in records))


# --- its save ---------------------------------------------------------------------------


def _save(run: Run, trainee: Trainee, state: TrainState) -> None:
    """What a run saves: checkpoint.pt, model.json and curves.png (rank 0 only; every process
    notes the step as saved)."""
    state.saved_at = state.step
    if not run.procs.main:
        return
    ema_state = trainee.ema.state_dict()
    model_hash = state_hash(ema_state)
    blob = {
        "format": CHECKPOINT_FORMAT,
        "step": state.step,
        "skipped": state.skipped,
        "elapsed_s": state.elapsed_s,
        "last": state.last,
        "config": run.cfg.to_dict(),
        "dataset": run.info,
        "model": trainee.model.state_dict(),
        "ema": ema_state,
        "optimizer": trainee.opt.state_dict(),
        "rng": rng_state(),
        "seed": run.seed,
        "processes": run.procs.world,
        "model_hash": model_hash,
    }
    save_checkpoint(checkpoint_path(run.work), blob)
    record = model_record(
        run.cfg, run.info, state, model_hash, run.seed, run.dev.type, run.procs.world, run.limit
    )
    write_json(run.work / "model.json", record)
    from .curves import plot_curves

    title = f"{run.cfg.name} on {run.info['samples']} maps"
    plot_curves(run.log_path, run.work / "curves.png", title=title)


# --- the loop and its step --------------------------------------------------------------


def _train_steps(run: Run, trainee: Trainee, state: TrainState) -> None:
    """Train from `state.step` until the run's step count, its time budget or Ctrl-C, logging
    every step and saving every `checkpoint_every` steps (and on Ctrl-C)."""
    cfg, procs, dev, options = run.cfg, run.procs, run.dev, run.options
    target = run.steps if run.steps is not None else math.inf
    minutes = options.minutes
    deadline = time.monotonic() + minutes * 60 if minutes is not None else math.inf
    sampler = StepBatches(len(run.dataset), cfg.batch_size, run.seed, state.step, procs.rank,
                          procs.world)  # fmt: skip
    loader = step_loader(run.dataset, sampler, options.workers, dev, run.seed)
    step = _Step(run, trainee)
    layout = training_memory_format(dev)  # the model's (_build)
    threads_before = use_cpu_threads(dev, cfg.cpu_threads)
    bar, task = progress_bar(options.progress and procs.main, target, state.step)
    averager = EMA(trainee.ema, trainee.model, cfg.ema_rate)
    t_last = time.monotonic()
    stop = 0
    mutating = False  # between opt.step() and the step's count: weights half-way updated
    # Rank 0 keeps the log; the other processes write nowhere.
    log = open(run.log_path if procs.main else os.devnull, "a")  # noqa: SIM115 (closed in finally)
    ctrl_c = CtrlCBetweenSteps()
    try:
        batches = iter(loader)
        while state.step < target and not stop:
            present, future = next(batches)
            present = present.to(dev, non_blocking=True, memory_format=layout)
            future = future.to(dev, non_blocking=True, memory_format=layout)
            values, grad_norm, stop, lr, kl_w = step.gradients(
                state.step, present, future, ctrl_c.stop_code(deadline)
            )
            skipped = step.skips(values, grad_norm)
            mutating = True
            if not skipped:
                trainee.opt.step()
                averager.update()
            state.step += 1
            mutating = False
            if ctrl_c.asked and not procs.distributed:  # (under DDP: agreed on the next step)
                stop = STOP_CTRL_C
            state.skipped += int(skipped)
            now = time.monotonic()
            state.elapsed_s += now - t_last
            t_last = now
            record = step_record(state, values, grad_norm, skipped, lr, kl_w)
            state.last = record
            log.write(json.dumps(record) + "\n")
            if state.step % options.log_every == 0:
                log.flush()
            if state.step % options.log_every == 0 or state.step >= target:
                bar.update(task, completed=state.step, description=progress_line(record))
            if state.step % options.checkpoint_every == 0:
                log.flush()
                _save(run, trainee, state)
        if stop == STOP_CTRL_C:  # Ctrl-C, honoured once the step was complete: not finished
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        # Keep what was done: the last completed step is a valid place to resume from (not
        # a step whose update was cut half-way: then the last checkpoint stays).
        log.flush()
        if state.step and not mutating:
            _save(run, trainee, state)
        raise
    finally:
        ctrl_c.restore()
        log.close()
        torch.set_num_threads(threads_before)
        bar.stop()


class _Step:
    """One optimisation step on a batch: the loss under autocast, the gradients (averaged over
    the processes under DDP), the clipped norm, and what every process agrees on. `run`
    needs only `cfg`, `procs`, `dev` and `seed`."""

    def __init__(self, run: Run, trainee: Trainee):
        cfg, procs, dev = run.cfg, run.procs, run.dev
        self.cfg, self.procs, self.dev, self.seed = cfg, procs, dev, run.seed
        self.model, self.opt = trainee.model, trainee.opt
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        # The latents' noise: the whole batch's from a generator seeded by (seed, step), of
        # which this process keeps its rows (see BatchNoise).
        self.noise_gen = torch.Generator(device=dev)
        self.rows_from = procs.rank * (cfg.batch_size // procs.world)
        self.objective, self.batch_mean = distributed_objective(procs, dev, self.model)

    def gradients(self, step: int, present, future, stop_code: int):
        """The loss terms of the whole batch (floats), the gradient norm, the agreed stop
        code, and the step's lr and KL weight; the update is left to the loop."""
        cfg, opt = self.cfg, self.opt
        lr = lr_at(cfg, step)
        for group in opt.param_groups:
            group["lr"] = lr
        kl_w = kl_weight_at(cfg, step)
        self.noise_gen.manual_seed(step_seed(self.seed, step))
        noise = BatchNoise(self.noise_gen, cfg.batch_size, self.rows_from)
        self.model.train()
        with autocast(self.dev):
            terms = self.objective(present, future, kl_w, noise, self.batch_mean)
        opt.zero_grad(set_to_none=True)
        terms.loss.backward()  # under DDP: the gradients averaged over the processes
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip, foreach=True))
        # The whole batch's loss terms; rank 0's gradient norm and time-budget decision,
        # so that every process skips, and stops, at the same step.
        values, grad_norm, stop = agree(self.procs, self.dev, terms, grad_norm, stop_code)
        return values, grad_norm, stop, lr, kl_w

    def skips(self, values: dict, grad_norm: float) -> bool:
        """VDVAE's guard: no update when the loss or the norm is not finite, or the norm is at
        least the skip threshold."""
        loss_ok = math.isfinite(values["loss"])
        return not (loss_ok and math.isfinite(grad_norm) and grad_norm < self.cfg.skip_threshold)


# --- what changes with the step: the warm-ups -------------------------------------------


def lr_at(cfg: ModelConfig, step: int) -> float:
    """Linear warm-up over `warmup_iters` steps, then constant (VDVAE)."""
    return cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_iters))


def kl_weight_at(cfg: ModelConfig, step: int) -> float:
    """The KL terms' weight: rising linearly to 1 over `kl_warmup_iters` steps (0: always 1)."""
    if cfg.kl_warmup_iters <= 0:
        return 1.0
    return min(1.0, (step + 1) / cfg.kl_warmup_iters)


# --- the weights sampling uses ----------------------------------------------------------


class EMA:
    """Exponential moving average of a model's parameters (buffers copied), in place."""

    def __init__(self, ema: torch.nn.Module, model: torch.nn.Module, rate: float):
        self.rate = rate
        self.targets = list(ema.parameters())
        self.sources = list(model.parameters())
        self.buffers = list(zip(ema.buffers(), model.buffers(), strict=True))

    @torch.no_grad()
    def update(self) -> None:
        # One fused call over all tensors, not a Python loop a tensor.
        torch._foreach_lerp_(self.targets, self.sources, 1.0 - self.rate)
        for target, source in self.buffers:
            target.copy_(source)


# --- when a run stops early: its time budget, and Ctrl-C between steps -------------------

# Why training stops after this step (0: it does not): a code, so that rank 0's decision is
# shared with every process in the step's one collective (`ddp.agree`).
STOP_TIME, STOP_CTRL_C = 1, 2


class CtrlCBetweenSteps:
    """While training: the first Ctrl-C (SIGINT) is noted and honoured after the current
    step, so the checkpoint saved is that of a complete step; a second one interrupts at
    once. Only in the main thread, where Python delivers signals."""

    def __init__(self):
        self.asked = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._note)

    def _note(self, signum, frame) -> None:
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True

    def stop_code(self, deadline: float) -> int:
        """Whether to stop after this step, and why (see `ddp.agree`)."""
        if self.asked:
            return STOP_CTRL_C
        return STOP_TIME if time.monotonic() >= deadline else 0

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


# --- the randomness: the seeds of a run and of each step's latent noise, and the global RNG
# states a checkpoint keeps (so a resume continues exactly) ------------------------------


def seed_all(seed: int) -> None:
    """Seed torch, numpy's global RNG (for any code using it) and Python's."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (for any code using the global RNG)
    random.seed(seed)


def step_seed(seed: int, step: int) -> int:
    """The seed of a step's latent noise (the same in every process and after a resume)."""
    return int(np.random.SeedSequence([seed, step, 0x2015E]).generate_state(1, np.uint64)[0])


def rng_state() -> dict:
    """torch's, numpy's global, Python's and (when present) CUDA's RNG states."""
    np_state = np.random.get_state()  # noqa: NPY002 (the legacy global state, restored too)
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what `rng_state` returned (as read back from a checkpoint)."""
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --- what a run reports: log.jsonl (one record per step) and the progress bar's line -----


def read_log(path: Path, upto: int) -> list[dict]:
    """The records of the log at `path` up to step `upto` (what a resume keeps)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            rec = json.loads(line)
            if rec.get("step", 0) <= upto:
                records.append(rec)
    return records


def step_record(state, values: dict, grad_norm: float, skipped: bool, lr: float, kl_w: float):
    """The log line of the step just counted in `state` (a TrainState)."""
    return {
        "step": state.step,
        **{k: round(v, 7) for k, v in values.items()},
        "grad_norm": round(grad_norm, 5) if math.isfinite(grad_norm) else None,
        "skipped": skipped,
        "skip_rate": round(state.skipped / state.step, 5),
        "lr": lr,
        "kl_weight": kl_w,
        "time_s": round(state.elapsed_s, 3),
    }


def progress_bar(enabled: bool, target: float, start: int):
    """The started bar (a quiet stand-in when not `enabled`) and its task."""
    from ..progress import bar as make_bar

    bar = make_bar(enabled)
    total = None if math.isinf(target) else int(target)
    task = bar.add_task("train", total=total, completed=start)
    bar.start()
    return bar, task


def progress_line(record: dict) -> str:
    """The bar's description after a step."""
    return (
        f"train  loss {record['loss']:.4f}"
        f"  cos {record['cos_distance']:.4f}  skip {record['skip_rate']:.1%}"
    )
