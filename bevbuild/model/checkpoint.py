"""Checkpoints of `bevbuild train`: writing one (and model.json, its readable summary),
reading one safely, whether a resume may continue from it, fitting its weights into a model
in one line of error, and the staging folder a run trains into.

A run never writes into the model folder it may replace: it trains into the hidden sibling
`models/.<name>.partial/` (checkpoints, log, model.json) and renames that over
`models/<name>/` only when it has finished. So a crash or Ctrl-C before the end leaves the
old model whole and usable, and the partial run's checkpoint is where `--resume` goes on.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from .. import __version__
from ..atomic import atomic_file
from ..errors import BevbuildError
from ..hashing import short
from ..workspace import portable
from .device import runtime

CHECKPOINT_FORMAT = "bevbuild-hvae-checkpoint/1"
MODEL_FORMAT = "bevbuild-model/1"  # model.json
CHECKPOINT = "checkpoint.pt"  # its name in a model folder (and in the staging folder)
# What every checkpoint holds, and the type of each (a damaged one names what it lacks).
REQUIRED = {
    "config": dict,
    "dataset": dict,
    "model": dict,
    "ema": dict,
    "optimizer": dict,
    "rng": dict,
    "step": int,
    "skipped": int,
    "elapsed_s": float | int,
    "model_hash": str,
}


def state_hash(state: dict[str, torch.Tensor]) -> str:
    """A short hash of a state dict's tensors (the identity of a trained model)."""
    h = hashlib.sha256()
    for key in sorted(state):
        # Flat in logical order, whatever the layout (a channels_last (1, C, 1, 1) tensor
        # counts as contiguous but has no unit stride).
        t = state[key].detach().cpu().contiguous().reshape(-1)
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return short(h)


def _portable(info: dict) -> dict:
    """The data's record with its path as the workspace names it (`workspace.portable`)."""
    return {**info, "path": portable(info["path"])} if "path" in info else info


def save_checkpoint(path: Path, blob: dict) -> None:
    """Write the checkpoint dict `blob` (every key of REQUIRED) to `path`, atomically; no
    absolute path is recorded (the same training gives the same record in any workspace)."""
    blob = {**blob, "dataset": _portable(blob["dataset"])} if "dataset" in blob else blob
    with atomic_file(path, "wb") as f:
        torch.save(blob, f)


def model_record(
    cfg, info: dict, state, model_hash: str, seed: int, device: str, processes: int, limit: dict
) -> dict:
    """model.json: the summary of a checkpoint (`state`: the run's TrainState)."""
    return {
        "format": MODEL_FORMAT,
        "config": cfg.to_dict(),
        "dataset": _portable(info),
        "step": state.step,
        "skipped": state.skipped,
        "skip_rate": round(state.skipped / state.step, 5) if state.step else 0.0,
        "train_minutes": round(state.elapsed_s / 60, 3),
        "train_limit": limit,
        "last": state.last,
        "model_hash": model_hash,
        "seed": seed,
        "device": device,
        "processes": processes,
        "runtime": runtime(),
        "version": __version__,
    }


def trained_as(config: dict) -> dict:
    """The config values a resumed run must share with its checkpoint (not the defaults of
    when to stop, the thread count or the notes)."""
    return {k: v for k, v in config.items() if k not in ("iterations", "cpu_threads", "notes")}


def check_resumable(ckpt: dict, config: dict, info: dict, path: Path) -> None:
    """One-line errors where a run of `config` (ModelConfig.to_dict()) on the data `info`
    cannot go on from the checkpoint `ckpt` read from `path`."""
    if trained_as(ckpt["config"]) != trained_as(config):
        raise BevbuildError(
            f"the checkpoint is of model config {ckpt['config'].get('name')!r} with other"
            " values; train afresh (without --resume) or pick that config",
            path,
        )
    for key in ("dim", "grid_size", "input_mode"):
        if ckpt["dataset"].get(key) != info[key]:
            raise BevbuildError(
                f"the checkpoint was trained on {key} {ckpt['dataset'].get(key)!r}, the"
                f" dataset has {info[key]!r}; train afresh (without --resume)",
                path,
            )


def load_checkpoint(path: Path) -> dict:
    """The checkpoint dict; a one-line BevbuildError when it is missing, corrupt, or lacks a
    key. Weights only: a checkpoint cannot carry code (`weights_only=True`)."""
    path = Path(path)
    if not path.is_file():
        raise BevbuildError("no checkpoint; train a model first (`bevbuild train`)", path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # zip, pickle and torch errors all mean the same to a user
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BevbuildError(f"corrupt checkpoint ({reason[:120]})", path) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise BevbuildError(f"not a {CHECKPOINT_FORMAT} checkpoint", path)
    for key, kind in REQUIRED.items():
        if key not in ckpt:
            raise BevbuildError(f"damaged checkpoint: no {key!r}", path)
        if not isinstance(ckpt[key], kind):
            raise BevbuildError(
                f"damaged checkpoint: {key!r} is a {type(ckpt[key]).__name__}", path
            )
    return ckpt


def load_weights(module: torch.nn.Module, state: dict, path: Path, what: str) -> None:
    """`module.load_state_dict(state)`, its failure told in one line: how many tensors are
    missing, unexpected or of another shape, and the first of them (torch lists them all)."""
    try:
        module.load_state_dict(state)
        return
    except (RuntimeError, TypeError, KeyError):
        pass
    want = module.state_dict()
    missing = [k for k in want if k not in state]
    unexpected = [k for k in state if k not in want]
    reshaped = [
        k
        for k in want
        if k in state
        and (not isinstance(state[k], torch.Tensor) or state[k].shape != want[k].shape)
    ]
    parts = []
    for label, keys in (("missing", missing), ("unexpected", unexpected), ("reshaped", reshaped)):
        if keys:
            parts.append(f"{len(keys)} {label} (first {keys[0]!r})")
    detail = ", ".join(parts) or "tensors of another type"
    raise BevbuildError(f"the {what} do not fit the model's config: {detail}", path)


def staging_dir(model_dir: Path) -> Path:
    """The hidden sibling a run trains into before it replaces `model_dir`."""
    model_dir = Path(model_dir)
    return model_dir.with_name(f".{model_dir.name}.partial")


def checkpoint_path(model_dir: Path) -> Path:
    """The checkpoint of the model (or staging) folder `model_dir`."""
    return Path(model_dir) / CHECKPOINT


def resumable(model_dir: Path) -> Path | None:
    """The checkpoint a resume continues from: an unfinished run's, else the model's own."""
    for path in (checkpoint_path(staging_dir(model_dir)), checkpoint_path(model_dir)):
        if path.is_file():
            return path
    return None
