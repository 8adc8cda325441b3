"""`bevbuild train`: fit the reference HVAE to WORKSPACE/bev/train.zarr.

AdamW with a linear learning-rate warm-up, an EMA of the weights (used for sampling),
gradient-norm clipping, and updates skipped when the gradient norm is not finite or at least
the skip threshold (VDVAE's guard; the skip rate is logged, since a threshold below the
typical gradient norm stalls training for good). CUDA when present, with bf16 autocast.

Output `WORKSPACE/models/<name>/`: `checkpoint.pt` (model, EMA, optimizer, step and every RNG
state; written atomically), `model.json` (config, the dataset it was trained on, hashes),
`recipe.toml`, `log.jsonl` (one line per step) and `curves.png` (the paper's Figure 4). A run
writes them into `models/.<name>.partial/` and renames that over `models/<name>/` when it has
finished (model/checkpoint.py), so an old model stays usable until a new one is complete.

Resuming continues exactly: the data order and the latents' noise are functions of (seed,
step) and the RNG states are restored, so on a CPU with a fixed seed the losses after
`--resume` equal those of an uninterrupted run.

Under `torchrun` (RANK, WORLD_SIZE, LOCAL_RANK set) the model trains with
DistributedDataParallel: NCCL on GPUs (cuda:LOCAL_RANK), gloo on CPUs. The config's batch size
is the global batch; each process reads its slice of every step's batch and draws its rows of
the batch's noise, so N processes compute the step a single process would (to float
rounding). Rank 0 alone writes files and prints.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import math
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from .. import __version__
from ..atomic import atomic_file, remove, replace_dir, write_json, write_text
from ..errors import BevbuildError
from ..hashing import short, short_hash
from .checkpoint import (
    CHECKPOINT_FORMAT,
    checkpoint_path,
    load_checkpoint,
    load_weights,
    resumable,
    staging_dir,
)
from .config import ModelConfig, get_config
from .vdvae import HVAE, BatchNoise

__all__ = ["CHECKPOINT_FORMAT", "load_checkpoint", "fit", "train"]  # re-exported for callers
MODEL_FORMAT = "bevbuild-model/1"
LOG_KEYS = ("loss", "elbo", "cos_distance", "kl_prior", "kl_pm")


# ---- device and data --------------------------------------------------------------------------


def pick_device(device: str = "auto") -> torch.device:
    """CUDA when present (for "auto"), else the CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def autocast(device: torch.device):
    """bf16 autocast on CUDA; nothing on the CPU (float32 there, for exact resumes)."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The sample order of one epoch: a permutation fixed by (seed, epoch)."""
    return np.random.default_rng([seed, epoch, 0x7EA1]).permutation(n)


class StepBatches(torch.utils.data.Sampler):
    """Index batches for steps `start`, `start + 1`, ... (endless). Step s takes positions
    s·B ... s·B + B - 1 of the concatenated epoch orders, so the batch of any step is known
    without replaying the ones before it.

    With `shards` > 1 (DDP) this is shard `shard`'s part of each step's batch of B: its
    B / shards consecutive rows, so the shards together read exactly the batch of B."""

    def __init__(
        self, n: int, batch_size: int, seed: int, start: int = 0, shard: int = 0, shards: int = 1
    ):
        if batch_size % shards:
            raise ValueError(f"batch size {batch_size} is not a multiple of {shards} shards")
        self.n, self.batch_size, self.seed, self.start = n, batch_size, seed, start
        self.shard, self.shards = shard, shards

    def global_batch(self, step: int) -> list[int]:
        out, pos = [], step * self.batch_size
        while len(out) < self.batch_size:
            epoch, offset = divmod(pos, self.n)
            order = epoch_order(self.n, self.seed, epoch)
            take = min(self.batch_size - len(out), self.n - offset)
            out += order[offset : offset + take].tolist()
            pos += take
        return out

    def batch(self, step: int) -> list[int]:
        size = self.batch_size // self.shards
        return self.global_batch(step)[self.shard * size : (self.shard + 1) * size]

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start
        while True:
            yield self.batch(step)
            step += 1


def open_training_dataset(path: Path, downsample: int):
    """`BevDataset` over the store at `path` in its stored mode (counts or dense)."""
    from ..dataset import BevDataset, open_dataset

    path = Path(path)
    if not path.exists():
        raise BevbuildError("no training dataset; run `bevbuild accumulate` first", path)
    store = open_dataset(path)
    mode = "counts" if store.attrs.get("mode") == "counts" else "dense"
    return BevDataset(path, downsample=downsample, mode=mode)


CLASS_FREQUENCY_SAMPLES = 256  # evenly spaced x* maps the class frequencies are counted on


def dataset_class_weights(dataset, power: float) -> torch.Tensor:
    """(C,) `class_balance` weights from the class frequencies of the observed cells of x*
    over up to CLASS_FREQUENCY_SAMPLES evenly spaced training samples."""
    from .loss import balanced_class_weights, class_frequencies

    if dataset.mode != "counts":
        raise BevbuildError("class_balance needs a counts dataset (class labels per cell)")
    n = len(dataset)
    picks = np.unique(np.linspace(0, n - 1, min(n, CLASS_FREQUENCY_SAMPLES)).round().astype(int))
    freq = sum(class_frequencies(dataset[int(i)][1][None]) for i in picks) / len(picks)
    return balanced_class_weights(freq, power)


def check_dataset(cfg: ModelConfig, dataset, path: Path | str, downsample: int) -> None:
    """One-line errors for a dataset the config cannot train on."""
    if len(dataset) == 0:
        raise BevbuildError("the training dataset has no samples", path)
    if int(dataset.dim) != cfg.dim:
        raise BevbuildError(
            f"dataset embeddings are {dataset.dim}-d but model config {cfg.name!r} is"
            f" {cfg.dim}-d; pick a config of this D (--model-config, [model] config)",
            path,
        )
    grid = int(dataset.grid_size)
    if grid != cfg.image_size:
        hint = ""
        full = grid * downsample
        if full % cfg.image_size == 0:
            hint = f"; set [train] downsample = {full // cfg.image_size}"
        raise BevbuildError(
            f"dataset grid is {grid}x{grid} (downsample {downsample}) but model config"
            f" {cfg.name!r} reads {cfg.image_size}x{cfg.image_size}{hint}",
            path,
        )


# ---- processes (torchrun) ---------------------------------------------------------------------


@dataclass(frozen=True)
class Processes:
    """This process's place among the training processes: one for a plain `bevbuild train`,
    WORLD_SIZE under torchrun."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes files and prints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def launched_processes() -> Processes:
    """From torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK); one process without it."""
    names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
    try:
        rank, world, local = (int(os.environ.get(k, d)) for k, d in zip(names, "010", strict=True))
    except ValueError:
        values = ", ".join(f"{k}={os.environ.get(k)!r}" for k in names)
        raise BevbuildError(f"bad torchrun environment ({values})") from None
    if world < 1 or not 0 <= rank < world or local < 0:
        raise BevbuildError(f"bad torchrun environment (RANK={rank}, WORLD_SIZE={world})")
    return Processes(rank, world, local)


def is_main_process() -> bool:
    """Rank 0 under torchrun, and always without it: whether to print and write."""
    return launched_processes().main


def _process_device(procs: Processes, device: str) -> torch.device:
    """The device of this process: cuda:LOCAL_RANK under torchrun on GPUs."""
    dev = pick_device(device)
    if not procs.distributed or dev.type != "cuda" or device not in ("auto", "cuda"):
        return dev
    if procs.local_rank >= torch.cuda.device_count():
        raise BevbuildError(
            f"LOCAL_RANK {procs.local_rank} but this node has {torch.cuda.device_count()}"
            " GPUs; start at most that many processes per node (--nproc_per_node)"
        )
    torch.cuda.set_device(procs.local_rank)
    return torch.device("cuda", procs.local_rank)


@contextlib.contextmanager
def _process_group(procs: Processes, dev: torch.device) -> Iterator[None]:
    """The process group of a torchrun launch (NCCL on GPUs, gloo on CPUs), destroyed after;
    nothing for a single process or when the caller has one already."""
    if not procs.distributed or dist.is_initialized():
        yield
        return
    if dev.type == "cuda":
        dist.init_process_group("nccl", device_id=dev)
    else:
        dist.init_process_group("gloo")
    try:
        yield
    finally:
        dist.destroy_process_group()


class _Objective(torch.nn.Module):
    """The training loss as a module's forward: DDP synchronises what its forward runs."""

    def __init__(self, model: HVAE):
        super().__init__()
        self.model = model

    def forward(self, present, future, kl_weight, noise, batch_mean):
        return self.model.loss(present, future, kl_weight, noise, batch_mean)


def _mean_over_processes(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    dist.all_reduce(t)
    return t / dist.get_world_size()


def _step_seed(seed: int, step: int) -> int:
    """The seed of a step's latent noise (the same in every process and after a resume)."""
    return int(np.random.SeedSequence([seed, step, 0x2015E]).generate_state(1, np.uint64)[0])


STOP_TIME, STOP_CTRL_C = 1, 2  # why training stops after this step (0: it does not)


def _agree(procs: Processes, dev, terms, grad_norm: float, stop: int):
    """What every process must agree on after a step, in one collective: the loss terms of
    the whole batch (the mean of the processes' slice means), and rank 0's gradient norm and
    stop decision (0, STOP_TIME or STOP_CTRL_C; the norms are equal anyway: DDP all-reduced
    the gradients)."""
    if not procs.distributed:
        return terms.as_floats(), grad_norm, stop
    values = torch.stack([v.detach().double() for v in vars(terms).values()]) / procs.world
    mine = [grad_norm, float(stop)] if procs.main else [0.0, 0.0]
    packed = torch.cat([values.to(dev), torch.tensor(mine, dtype=torch.float64, device=dev)])
    dist.all_reduce(packed)
    out = packed.tolist()
    return dict(zip(vars(terms), out[:-2], strict=True)), out[-2], round(out[-1])


def _same_start(procs: Processes, step: int, path: Path) -> None:
    """Every process must resume from the same step (one checkpoint, on a shared disk)."""
    if not procs.distributed:
        return
    steps = torch.tensor([step], dtype=torch.int64)
    if dist.get_backend() == "nccl":
        steps = steps.cuda()
    gathered = [torch.zeros_like(steps) for _ in range(procs.world)]
    dist.all_gather(gathered, steps)
    seen = [int(t) for t in gathered]
    if len(set(seen)) > 1:
        raise BevbuildError(
            f"the processes would start at different steps {seen}: every node must see the"
            " same model directory (a shared filesystem)",
            path,
        )


# ---- checkpoints ------------------------------------------------------------------------------


def _rng_state() -> dict:
    np_state = np.random.get_state()  # noqa: NPY002 (the legacy global state, restored too)
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def state_hash(state: dict[str, torch.Tensor]) -> str:
    """A short hash of a state dict's tensors (the identity of a trained model)."""
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return short(h)


# ---- training ---------------------------------------------------------------------------------


@dataclass
class TrainState:
    step: int = 0  # completed steps
    skipped: int = 0  # skipped updates so far
    elapsed_s: float = 0.0  # training wall time over all runs
    last: dict = field(default_factory=dict)  # the last step's log record


def lr_at(cfg: ModelConfig, step: int) -> float:
    """Linear warm-up over `warmup_iters` steps, then constant (VDVAE)."""
    return cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_iters))


def kl_weight_at(cfg: ModelConfig, step: int) -> float:
    if cfg.kl_warmup_iters <= 0:
        return 1.0
    return min(1.0, (step + 1) / cfg.kl_warmup_iters)


class EMA:
    """Exponential moving average of a model's parameters (buffers copied), in place."""

    def __init__(self, ema: torch.nn.Module, model: torch.nn.Module, rate: float):
        self.rate = rate
        self.targets = list(ema.parameters())
        self.sources = list(model.parameters())
        self.buffers = list(zip(ema.buffers(), model.buffers(), strict=True))

    @torch.no_grad()
    def update(self) -> None:
        # One fused call over all tensors: the per-tensor Python loop cost 10% of a step.
        torch._foreach_lerp_(self.targets, self.sources, 1.0 - self.rate)
        for target, source in self.buffers:
            target.copy_(source)


def _read_log(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            rec = json.loads(line)
            if rec.get("step", 0) <= upto:
                records.append(rec)
    return records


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
    dev = _process_device(procs, device)
    with _process_group(procs, dev):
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
    main = procs.main
    # Everything is written into the staging folder, which replaces model_dir at the end
    # (model/checkpoint.py): until then the old model stays whole.
    work = staging_dir(model_dir)
    source = resumable(model_dir) if resume else None
    if resume and source is None and main:  # said, not refused: a requeued job starts so
        print(f"warning: {model_dir}: no checkpoint to resume from; training from step 0",
              file=sys.stderr)  # fmt: skip
    if main:
        if source is None or source.parent != work:
            remove(work)  # a fresh run, or one going on from the finished model
        work.mkdir(parents=True, exist_ok=True)
    ckpt_path = checkpoint_path(work)
    log_path = work / "log.jsonl"
    table = dataset.embedding_table if dataset.mode == "counts" else None
    info = {
        "dim": int(dataset.dim),
        "grid_size": int(dataset.grid_size),
        "input_mode": dataset.mode,
        "num_classes": int(dataset.num_classes),
        "samples": len(dataset),
        **(dataset_info or {}),
    }

    ckpt = None
    if source is not None:
        ckpt = load_checkpoint(source)
        if _trained_as(ckpt["config"]) != _trained_as(cfg.to_dict()):
            raise BevbuildError(
                f"the checkpoint is of model config {ckpt['config'].get('name')!r} with other"
                " values; train afresh (without --resume) or pick that config",
                source,
            )
        for key in ("dim", "grid_size", "input_mode"):
            if ckpt["dataset"].get(key) != info[key]:
                raise BevbuildError(
                    f"the checkpoint was trained on {key} {ckpt['dataset'].get(key)!r}, the"
                    f" dataset has {info[key]!r}; train afresh (without --resume)",
                    source,
                )
    # Every process has read the checkpoint before rank 0 writes anything below.
    _same_start(procs, ckpt["step"] if ckpt is not None else 0, source or ckpt_path)

    # Tiny gradients and Adam moments go subnormal on the CPU, and subnormal arithmetic is
    # 10x slower there (measured: 11.9 s vs 1.0 s per `small` step). Flush them to zero.
    torch.set_flush_denormal(True)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (for any code using the global RNG)
    random.seed(seed)
    model = HVAE(cfg, table).to(dev)
    if model.class_weights is not None and ckpt is None:  # a resume restores them
        model.class_weights.copy_(dataset_class_weights(dataset, cfg.class_balance))
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(
        model.parameters(),
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        betas=cfg.adam_betas,
        foreach=True,  # also on the CPU: hundreds of small tensors
    )
    state = TrainState()
    if ckpt is not None:
        load_weights(model, ckpt["model"], source, "checkpoint's weights")
        load_weights(ema, ckpt["ema"], source, "checkpoint's EMA weights")
        try:
            opt.load_state_dict(ckpt["optimizer"])
            _set_rng_state(ckpt["rng"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            reason = f"damaged checkpoint: optimizer or RNG state ({exc})"
            raise BevbuildError(reason, source) from None
        state = TrainState(ckpt["step"], ckpt["skipped"], ckpt["elapsed_s"], ckpt.get("last", {}))
        if main:
            records = _read_log(source.parent / "log.jsonl", state.step)
            write_text(log_path, "".join(json.dumps(r) + "\n" for r in records))
    elif main:
        log_path.touch()
    if recipe is not None and main:
        recipe.write_resolved(work)

    if steps is None and minutes is None:
        steps = cfg.iterations
    limit = {"steps": steps, "minutes": minutes}  # what this run trained to (model.json)
    target = steps if steps is not None else math.inf
    deadline = time.monotonic() + minutes * 60 if minutes is not None else math.inf

    saved_at = ckpt["step"] if ckpt is not None else -1

    def save() -> None:
        nonlocal saved_at
        saved_at = state.step
        if not main:
            return
        ema_state = ema.state_dict()
        model_hash = state_hash(ema_state)
        blob = {
            "format": CHECKPOINT_FORMAT,
            "step": state.step,
            "skipped": state.skipped,
            "elapsed_s": state.elapsed_s,
            "last": state.last,
            "config": cfg.to_dict(),
            "dataset": info,
            "model": model.state_dict(),
            "ema": ema_state,
            "optimizer": opt.state_dict(),
            "rng": _rng_state(),
            "seed": seed,
            "processes": procs.world,
            "model_hash": model_hash,
        }
        with atomic_file(ckpt_path, "wb") as f:
            torch.save(blob, f)
        write_json(
            work / "model.json", _model_json(cfg, info, state, model_hash, seed, dev, procs, limit)
        )
        from .curves import plot_curves

        title = f"{cfg.name} on {info['samples']} maps"
        plot_curves(log_path, work / "curves.png", title=title)

    sampler = StepBatches(len(dataset), cfg.batch_size, seed, state.step, procs.rank, procs.world)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=workers,
        pin_memory=dev.type == "cuda",
        generator=torch.Generator().manual_seed(seed),  # keeps the global RNG untouched
        worker_init_fn=_one_thread_worker if workers else None,
    )
    # The latents' noise: the whole batch's from a generator seeded by (seed, step), of
    # which this process keeps its rows (see BatchNoise).
    noise_gen = torch.Generator(device=dev)
    rows_from = procs.rank * (cfg.batch_size // procs.world)
    objective: torch.nn.Module = _Objective(model)
    batch_mean = None
    if procs.distributed:
        objective = torch.nn.parallel.DistributedDataParallel(
            objective,
            device_ids=[dev.index] if dev.type == "cuda" else None,
            forward_sync_buffers=False,  # the only buffer is the constant embedding table
        )
        batch_mean = _mean_over_processes
    threads_before = torch.get_num_threads()
    if dev.type == "cpu" and cfg.cpu_threads > 0:
        torch.set_num_threads(cfg.cpu_threads)
    bar, task = _progress(progress and main, target, state.step)
    params = [p for p in model.parameters() if p.requires_grad]
    averager = EMA(ema, model, cfg.ema_rate)
    run_start = time.monotonic()
    t_last = run_start
    stop = 0
    mutating = False  # between opt.step() and the step's count: weights half-way updated
    # Rank 0 keeps the log; the other processes write nowhere.
    log = open(log_path if main else os.devnull, "a")  # noqa: SIM115 (closed in finally)
    ctrl_c = _CtrlCBetweenSteps()
    try:
        batches = iter(loader)
        while state.step < target and not stop:
            present, future = next(batches)
            present = present.to(dev, non_blocking=True)
            future = future.to(dev, non_blocking=True)
            lr = lr_at(cfg, state.step)
            for group in opt.param_groups:
                group["lr"] = lr
            kl_w = kl_weight_at(cfg, state.step)
            noise_gen.manual_seed(_step_seed(seed, state.step))
            noise = BatchNoise(noise_gen, cfg.batch_size, rows_from)
            model.train()
            with autocast(dev):
                terms = objective(present, future, kl_w, noise, batch_mean)
            opt.zero_grad(set_to_none=True)
            terms.loss.backward()  # under DDP: the gradients averaged over the processes
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip, foreach=True))
            # The whole batch's loss terms; rank 0's gradient norm and time-budget decision,
            # so that every process skips, and stops, at the same step.
            values, grad_norm, stop = _agree(
                procs, dev, terms, grad_norm, ctrl_c.stop_code(deadline)
            )
            loss_ok = math.isfinite(values["loss"])
            skipped = not (loss_ok and math.isfinite(grad_norm) and grad_norm < cfg.skip_threshold)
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
            record = {
                "step": state.step,
                **{k: round(v, 7) for k, v in values.items()},
                "grad_norm": round(grad_norm, 5) if math.isfinite(grad_norm) else None,
                "skipped": skipped,
                "skip_rate": round(state.skipped / state.step, 5),
                "lr": lr,
                "kl_weight": kl_w,
                "time_s": round(state.elapsed_s, 3),
            }
            state.last = record
            log.write(json.dumps(record) + "\n")
            if state.step % log_every == 0:
                log.flush()
            if state.step % log_every == 0 or state.step >= target:
                bar.update(
                    task,
                    completed=state.step,
                    description=f"train  loss {record['loss']:.4f}"
                    f"  cos {record['cos_distance']:.4f}  skip {record['skip_rate']:.1%}",
                )
            if state.step % checkpoint_every == 0:
                log.flush()
                save()
        if stop == STOP_CTRL_C:  # Ctrl-C, honoured once the step was complete: not finished
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        # Keep what was done: the last completed step is a valid place to resume from (not
        # a step whose update was cut half-way: then the last checkpoint stays).
        log.flush()
        if state.step and not mutating:
            save()
        raise
    finally:
        ctrl_c.restore()
        log.close()
        torch.set_num_threads(threads_before)
        bar.stop()
    if saved_at != state.step or not ckpt_path.exists():  # (a no-op but on rank 0)
        save()
    if main:  # complete: the new model replaces the old one in one rename
        replace_dir(work, model_dir)
    if procs.distributed:  # every process returns once rank 0's files are complete
        dist.barrier(device_ids=[dev.index] if dev.type == "cuda" else None)
    return model_dir


class _CtrlCBetweenSteps:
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
        """Whether to stop after this step, and why (see _agree)."""
        if self.asked:
            return STOP_CTRL_C
        return STOP_TIME if time.monotonic() >= deadline else 0

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def _trained_as(config: dict) -> dict:
    """The config values a resumed run must share with its checkpoint (not the defaults of
    when to stop, the thread count or the notes)."""
    return {k: v for k, v in config.items() if k not in ("iterations", "cpu_threads", "notes")}


def _one_thread_worker(_worker_id: int) -> None:
    """A DataLoader process: one torch and one BLAS thread, so that loaders and the training
    threads do not oversubscribe the cores (oversubscribed OpenMP threads spin on each other:
    measured 8x slower steps on a loaded 2-core machine)."""
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # an optional speed-up only
        pass


def _model_json(
    cfg, info, state: TrainState, model_hash: str, seed: int, dev, procs: Processes, limit: dict
) -> dict:
    return {
        "format": MODEL_FORMAT,
        "config": cfg.to_dict(),
        "dataset": info,
        "step": state.step,
        "skipped": state.skipped,
        "skip_rate": round(state.skipped / state.step, 5) if state.step else 0.0,
        "train_minutes": round(state.elapsed_s / 60, 3),
        "train_limit": limit,
        "last": state.last,
        "model_hash": model_hash,
        "seed": seed,
        "device": dev.type,
        "processes": procs.world,
        "version": __version__,
    }


def _progress(enabled: bool, target: float, start: int):
    from ..progress import bar as progress_bar

    bar = progress_bar(enabled)
    total = None if math.isinf(target) else int(target)
    task = bar.add_task("train", total=total, completed=start)
    bar.start()
    return bar, task


def dataset_fingerprint(path: Path, dataset) -> str:
    """A short hash of what the training dataset is: its recipe hash, size and shape."""
    attrs = dict(getattr(dataset, "attrs", {}) or {})
    blob = json.dumps(
        [attrs.get("recipe_hash"), attrs.get("version"), len(dataset), dataset.grid_size,
         dataset.dim, dataset.mode],
        default=str,
    )  # fmt: skip
    return short_hash(blob)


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

    `model_config` overrides `[model] config`; `steps`/`minutes` override `[train]`'s."""
    cfg = get_config(model_config or recipe.model.config)
    if recipe.train.batch_size is not None:
        cfg = cfg.replace(batch_size=recipe.train.batch_size)
    downsample = recipe.train.downsample
    path = ws.dataset("train")
    dataset = open_training_dataset(path, downsample)
    check_dataset(cfg, dataset, path, downsample)
    if steps is None and minutes is None:
        steps, minutes = recipe.train.steps, recipe.train.minutes
    info = {
        "path": str(path),
        "downsample": downsample,
        "hash": dataset_fingerprint(path, dataset),
        "recipe_hash": (getattr(dataset, "attrs", {}) or {}).get("recipe_hash"),
        "embedding_model": (getattr(dataset, "attrs", {}) or {}).get("embedding_model"),
    }
    return fit(
        ws.model(recipe.model.name),
        cfg,
        dataset,
        seed=recipe.seed,
        steps=steps,
        minutes=minutes,
        resume=resume,
        progress=progress,
        workers=recipe.train.workers,
        checkpoint_every=recipe.train.checkpoint_every,
        log_every=recipe.train.log_every,
        dataset_info=info,
        recipe=recipe,
    )
