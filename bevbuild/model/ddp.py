"""Training under `torchrun`: this process's rank, its device, the process group, the
DistributedDataParallel wrapper and the few collectives the loop needs.

Under torchrun (RANK, WORLD_SIZE, LOCAL_RANK set) the model trains with
DistributedDataParallel: NCCL on GPUs (cuda:LOCAL_RANK), gloo on CPUs. The config's batch size
is the global batch; each process reads its slice of every step's batch and draws its rows of
the batch's noise, so N processes compute the step a single process would (to float
rounding). Rank 0 alone writes files and prints. Without torchrun everything here is a no-op
for the one process.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from ..errors import BevbuildError
from .device import pick_device
from .vdvae import HVAE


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


def process_device(procs: Processes, device: str) -> torch.device:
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
def process_group(procs: Processes, dev: torch.device) -> Iterator[None]:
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


class Objective(torch.nn.Module):
    """The training loss as a module's forward: DDP synchronises what its forward runs."""

    def __init__(self, model: HVAE):
        super().__init__()
        self.model = model

    def forward(self, present, future, kl_weight, noise, batch_mean):
        return self.model.loss(present, future, kl_weight, noise, batch_mean)


def mean_over_processes(t: torch.Tensor) -> torch.Tensor:
    """The mean of `t` over the processes (the whole batch's, of the slices' means)."""
    t = t.clone()
    dist.all_reduce(t)
    return t / dist.get_world_size()


def distributed_objective(procs: Processes, dev: torch.device, model: HVAE):
    """The loss module to call, and the `batch_mean` its loss needs (None: one process):
    under torchrun the objective wrapped in DistributedDataParallel, which averages the
    gradients over the processes."""
    objective: torch.nn.Module = Objective(model)
    if not procs.distributed:
        return objective, None
    objective = torch.nn.parallel.DistributedDataParallel(
        objective,
        device_ids=[dev.index] if dev.type == "cuda" else None,
        forward_sync_buffers=False,  # the only buffer is the constant embedding table
    )
    return objective, mean_over_processes


def agree(procs: Processes, dev, terms, grad_norm: float, stop: int):
    """What every process must agree on after a step, in one collective: the loss terms of
    the whole batch (the mean of the processes' slice means), and rank 0's gradient norm and
    stop decision (0 or a reason, `trainer.STOP_TIME` or `STOP_CTRL_C`; the norms are equal
    anyway: DDP all-reduced the gradients)."""
    if not procs.distributed:
        return terms.as_floats(), grad_norm, stop
    values = torch.stack([v.detach().double() for v in vars(terms).values()]) / procs.world
    mine = [grad_norm, float(stop)] if procs.main else [0.0, 0.0]
    packed = torch.cat([values.to(dev), torch.tensor(mine, dtype=torch.float64, device=dev)])
    dist.all_reduce(packed)
    out = packed.tolist()
    return dict(zip(vars(terms), out[:-2], strict=True)), out[-2], round(out[-1])


def same_start(procs: Processes, step: int, path: Path) -> None:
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


def wait_for_all(procs: Processes, dev: torch.device) -> None:
    """Under torchrun: return once every process is here (rank 0's files are complete)."""
    if procs.distributed:
        dist.barrier(device_ids=[dev.index] if dev.type == "cuda" else None)
