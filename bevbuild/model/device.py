"""Where the model runs: the device, its autocast, and the CPU's threads and floats.

Training and sampling both use these (`predictor.py` needs nothing else of training).
"""

from __future__ import annotations

import contextlib

import torch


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


def training_memory_format(device: torch.device) -> torch.memory_format:
    """channels_last on the CPU, where oneDNN's 3x3 convolutions then read and write NHWC
    without reordering at every call; NCHW on CUDA, where no gain was shown (docs/model.md,
    "Training")."""
    return torch.channels_last if device.type == "cpu" else torch.contiguous_format


def flush_denormals() -> None:
    """Flush subnormal floats to zero: tiny gradients and Adam moments go subnormal on the
    CPU, where subnormal arithmetic is many times slower (docs/model.md, "Training")."""
    torch.set_flush_denormal(True)


def use_cpu_threads(device: torch.device, threads: int) -> int:
    """Set torch's threads to `threads` on a CPU (0: leave torch's default); the count before,
    to restore with `torch.set_num_threads`."""
    before = torch.get_num_threads()
    if device.type == "cpu" and threads > 0:
        torch.set_num_threads(threads)
    return before


def one_thread_worker(_worker_id: int) -> None:
    """A DataLoader process: one torch and one BLAS thread, so that loaders and the training
    threads do not oversubscribe the cores (oversubscribed OpenMP threads spin on each
    other)."""
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # an optional speed-up only
        pass


def runtime() -> dict:
    """What of the numeric runtime a model or a score depends on: torch's version, the CPU
    kernels it dispatches to (AVX2, AVX512, …; `ATEN_CPU_CAPABILITY` overrides), the oneDNN
    version and the thread count. Float rounding differs between kernels, so two CPUs can
    train two models from the same seed."""
    import re

    onednn = re.search(r"(?:MKL-DNN|oneDNN) v([\w.]+)", torch.__config__.show())
    return {
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "onednn": onednn.group(1) if onednn else None,
        "threads": torch.get_num_threads(),
    }
