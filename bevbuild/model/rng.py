"""The randomness of training: the seeds of a run and of each step's latent noise, and the
global RNG states a checkpoint keeps (so a resume continues exactly)."""

from __future__ import annotations

import random

import numpy as np
import torch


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
