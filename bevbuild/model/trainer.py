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
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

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
from .ema import EMA
from .rng import rng_state, seed_all, set_rng_state, step_seed
from .schedule import kl_weight_at, lr_at
from .stopping import STOP_CTRL_C, CtrlCBetweenSteps
from .train_log import progress_bar, progress_line, read_log, step_record
from .vdvae import HVAE, BatchNoise


@dataclass
class TrainState:
    step: int = 0  # completed steps
    skipped: int = 0  # skipped updates so far
    elapsed_s: float = 0.0  # training wall time over all runs
    last: dict = field(default_factory=dict)  # the last step's log record


def fit(
    model_dir: str | Path,
    cfg: ModelConfig,
    dataset,
    *,
    seed: int = 0,
    steps: int | None = None,
    minutes: float | None = None,
    resume: bool = False,
    progress: bool = True,
    workers: int = 0,
    checkpoint_every: int = 200,
    log_every: int = 10,
    device: str = "auto",
    dataset_info: dict | None = None,
    recipe=None,
) -> Path:
    """Train `cfg` on `dataset` (BevDataset's interface) into `model_dir`. `steps` is the
    total step count to reach (a resumed run continues towards it); `minutes` bounds this
    run's wall time. Neither: the config's `iterations`.

    Under torchrun every process calls this: it joins the process group (or uses the
    caller's), trains its slice of each global batch of `cfg.batch_size` under DDP, and rank
    0 alone writes `model_dir`."""
    procs = launched_processes()
    if cfg.batch_size % procs.world:
        raise BevbuildError(
            f"the batch size {cfg.batch_size} is the global batch and must be a multiple of"
            f" the {procs.world} processes (WORLD_SIZE); set [train] batch_size"
        )
    dev = process_device(procs, device)
    with process_group(procs, dev):
        return _fit(
            Path(model_dir), cfg, dataset, procs, dev, seed=seed, steps=steps, minutes=minutes,
            resume=resume, progress=progress, workers=workers, checkpoint_every=checkpoint_every,
            log_every=log_every, dataset_info=dataset_info, recipe=recipe,
        )  # fmt: skip


def _fit(
    model_dir: Path,
    cfg: ModelConfig,
    dataset,
    procs: Processes,
    dev: torch.device,
    *,
    seed: int,
    steps: int | None,
    minutes: float | None,
    resume: bool,
    progress: bool,
    workers: int,
    checkpoint_every: int,
    log_every: int,
    dataset_info: dict | None,
    recipe,
) -> Path:
    work, source = _staging(model_dir, procs, resume)
    info = dataset_summary(dataset, dataset_info)
    ckpt = None
    if source is not None:
        ckpt = load_checkpoint(source)
        check_resumable(ckpt, cfg.to_dict(), info, source)
    # Every process has read the checkpoint before rank 0 writes anything below.
    same_start(procs, ckpt["step"] if ckpt is not None else 0, source or checkpoint_path(work))

    flush_denormals()
    seed_all(seed)
    model, ema, opt = _build(cfg, dataset, dev, fresh=ckpt is None)
    state = TrainState() if ckpt is None else _restore(ckpt, source, model, ema, opt)
    if procs.main:
        _start_log(work / "log.jsonl", source, state.step)
        if recipe is not None:
            recipe.write_resolved(work)

    if steps is None and minutes is None:
        steps = cfg.iterations
    limit = {"steps": steps, "minutes": minutes}  # what this run trained to (model.json)
    saver = _Saver(work, cfg, info, model, ema, opt, state, seed, dev, procs, limit)
    saver.saved_at = ckpt["step"] if ckpt is not None else -1
    _train_steps(
        saver, dataset, seed=seed, target=steps if steps is not None else math.inf,
        deadline=time.monotonic() + minutes * 60 if minutes is not None else math.inf,
        progress=progress, workers=workers, checkpoint_every=checkpoint_every,
        log_every=log_every,
    )  # fmt: skip
    if saver.saved_at != state.step or not checkpoint_path(work).exists():  # (no-op off rank 0)
        saver.save()
    if procs.main:  # complete: the new model replaces the old one in one rename
        replace_dir(work, model_dir)
    wait_for_all(procs, dev)  # every process returns once rank 0's files are complete
    return model_dir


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


def _build(cfg: ModelConfig, dataset, dev: torch.device, fresh: bool):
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
        fused=True,  # one kernel a tensor, also on the CPU: 858 tensors in `small`
    )
    return model, ema, opt


def _restore(ckpt: dict, source: Path, model, ema, opt) -> TrainState:
    """Weights, EMA, optimizer and RNG states from the checkpoint; where training was."""
    load_weights(model, ckpt["model"], source, "checkpoint's weights")
    load_weights(ema, ckpt["ema"], source, "checkpoint's EMA weights")
    try:
        opt.load_state_dict(ckpt["optimizer"])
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


class _Saver:
    """What a run has to save: checkpoint.pt, model.json and curves.png (rank 0 only)."""

    def __init__(self, work, cfg, info, model, ema, opt, state, seed, dev, procs, limit):
        self.work, self.cfg, self.info = work, cfg, info
        self.model, self.ema, self.opt, self.state = model, ema, opt, state
        self.seed, self.dev, self.procs, self.limit = seed, dev, procs, limit
        self.log_path = work / "log.jsonl"
        self.saved_at = -1  # the step last saved

    def save(self) -> None:
        state = self.state
        self.saved_at = state.step
        if not self.procs.main:
            return
        ema_state = self.ema.state_dict()
        model_hash = state_hash(ema_state)
        blob = {
            "format": CHECKPOINT_FORMAT,
            "step": state.step,
            "skipped": state.skipped,
            "elapsed_s": state.elapsed_s,
            "last": state.last,
            "config": self.cfg.to_dict(),
            "dataset": self.info,
            "model": self.model.state_dict(),
            "ema": ema_state,
            "optimizer": self.opt.state_dict(),
            "rng": rng_state(),
            "seed": self.seed,
            "processes": self.procs.world,
            "model_hash": model_hash,
        }
        save_checkpoint(checkpoint_path(self.work), blob)
        record = model_record(
            self.cfg, self.info, state, model_hash, self.seed, self.dev.type, self.procs.world,
            self.limit,
        )  # fmt: skip
        write_json(self.work / "model.json", record)
        from .curves import plot_curves

        title = f"{self.cfg.name} on {self.info['samples']} maps"
        plot_curves(self.log_path, self.work / "curves.png", title=title)


class _Step:
    """One optimisation step on a batch: the loss under autocast, the gradients (averaged over
    the processes under DDP), the clipped norm, and what every process agrees on."""

    def __init__(self, saver: _Saver, seed: int):
        cfg, procs, dev = saver.cfg, saver.procs, saver.dev
        self.cfg, self.procs, self.dev, self.seed = cfg, procs, dev, seed
        self.model, self.opt = saver.model, saver.opt
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        # The latents' noise: the whole batch's from a generator seeded by (seed, step), of
        # which this process keeps its rows (see BatchNoise).
        self.noise_gen = torch.Generator(device=dev)
        self.rows_from = procs.rank * (cfg.batch_size // procs.world)
        self.objective, self.batch_mean = distributed_objective(procs, dev, self.model)

    def gradients(self, step: int, present, future, stop_code: int):
        """The loss terms of the whole batch (floats), the gradient norm, the agreed stop
        code, and the step's lr and KL weight; the update is left to `update`."""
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


def _train_steps(
    saver: _Saver,
    dataset,
    *,
    seed: int,
    target: float,
    deadline: float,
    progress: bool,
    workers: int,
    checkpoint_every: int,
    log_every: int,
) -> None:
    """Train from `saver.state.step` until `target` steps, the deadline or Ctrl-C, logging
    every step and saving every `checkpoint_every` steps (and on Ctrl-C)."""
    cfg, procs, dev, state = saver.cfg, saver.procs, saver.dev, saver.state
    model, opt = saver.model, saver.opt
    sampler = StepBatches(len(dataset), cfg.batch_size, seed, state.step, procs.rank, procs.world)
    loader = step_loader(dataset, sampler, workers, dev, seed)
    step = _Step(saver, seed)
    layout = training_memory_format(dev)  # the model's (_build)
    threads_before = use_cpu_threads(dev, cfg.cpu_threads)
    bar, task = progress_bar(progress and procs.main, target, state.step)
    averager = EMA(saver.ema, model, cfg.ema_rate)
    t_last = time.monotonic()
    stop = 0
    mutating = False  # between opt.step() and the step's count: weights half-way updated
    # Rank 0 keeps the log; the other processes write nowhere.
    log = open(saver.log_path if procs.main else os.devnull, "a")  # noqa: SIM115 (closed in finally)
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
                opt.step()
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
            if state.step % log_every == 0:
                log.flush()
            if state.step % log_every == 0 or state.step >= target:
                bar.update(task, completed=state.step, description=progress_line(record))
            if state.step % checkpoint_every == 0:
                log.flush()
                saver.save()
        if stop == STOP_CTRL_C:  # Ctrl-C, honoured once the step was complete: not finished
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        # Keep what was done: the last completed step is a valid place to resume from (not
        # a step whose update was cut half-way: then the last checkpoint stays).
        log.flush()
        if state.step and not mutating:
            saver.save()
        raise
    finally:
        ctrl_c.restore()
        log.close()
        torch.set_num_threads(threads_before)
        bar.stop()
