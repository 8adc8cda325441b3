"""Sampling from a trained model: `load_predictor(WORKSPACE/models/<name>)`.

The predictor holds the EMA weights. Conditional sampling runs the posterior-matching encoder
on x once and decodes all n draws of a map in one batched pass; unconditional sampling draws
every latent from the prior at a temperature. Outputs are unit embedding maps (B, n, D, H, W).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor

from ..errors import BevbuildError
from .config import ModelConfig
from .train import autocast, load_checkpoint, pick_device
from .vdvae import HVAE


class Predictor:
    """A trained HVAE for sampling (no gradients, EMA weights, eval mode)."""

    def __init__(self, model: HVAE, meta: dict, device: torch.device, model_dir: Path):
        self.model = model.eval().requires_grad_(False)
        self.meta = meta
        self.device = device
        self.model_dir = model_dir
        self.config: ModelConfig = model.cfg

    @property
    def input_mode(self) -> str:
        """ "counts" or "dense": how to open a dataset (BevDataset(mode=...)) for this model."""
        return self.model.input_mode

    @property
    def downsample(self) -> int:
        return int(self.meta["dataset"].get("downsample", 1))

    @property
    def grid_size(self) -> int:
        return self.config.image_size

    @property
    def dim(self) -> int:
        return self.config.dim

    @property
    def in_channels(self) -> int:
        return self.model.in_channels

    @property
    def embedding_table(self) -> Tensor | None:
        """(C, D) for counts models: dense(x) = einsum("bchw,cd->bdhw", x, E)."""
        return self.model.embedding_table

    @property
    def model_hash(self) -> str:
        return self.meta["model_hash"]

    @property
    def step(self) -> int:
        return int(self.meta["step"])

    def _check(self, present: Tensor) -> None:
        want = (self.in_channels, self.grid_size, self.grid_size)
        if present.ndim != 4 or tuple(present.shape[1:]) != want:
            raise BevbuildError(
                f"input of shape {tuple(present.shape)}; this model reads (B, {want[0]},"
                f" {want[1]}, {want[2]}) {self.input_mode} maps (downsample {self.downsample})",
                self.model_dir,
            )

    @torch.inference_mode()
    def sample(self, present: Tensor, n: int) -> Tensor:
        """(B, n, D, H, W) float32 unit maps given x (B, Cin, H, W), on x's device."""
        self._check(present)
        with autocast(self.device):
            out = self.model.sample(present.to(self.device, torch.float32), n)
        return out.float().to(present.device)

    @torch.inference_mode()
    def sample_features(self, present: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
        """`sample` before its 1x1 head: features h (B, n, width, H, W) and the head's
        weight W (D, width) and bias b (D,), so that the draws are normalise(W h + b).
        Scores that are linear in the draws can then skip the D-channel maps."""
        self._check(present)
        with autocast(self.device):
            h = self.model.sample_features(present.to(self.device, torch.float32), n)
        head = self.model.decoder.out
        return h.float().to(present.device), head.weight.flatten(1), head.bias

    @torch.inference_mode()
    def unconditional(self, n: int, temperature: float = 0.8) -> Tensor:
        """(n, D, H, W) float32 unit maps drawn from the prior (on the CPU)."""
        with autocast(self.device):
            out = self.model.unconditional(n, temperature)
        return out.float().cpu()

    @torch.inference_mode()
    def reconstruct(self, future: Tensor) -> Tensor:
        """(B, D, H, W) decoded from the oracle posterior of x* (the upper bound)."""
        self._check(future)
        with autocast(self.device):
            out = self.model.reconstruct(future.to(self.device, torch.float32))
        return out.float().to(future.device)


def load_predictor(model_dir: str | Path, device: str = "auto") -> Predictor:
    """The model in `model_dir` (checkpoint.pt + model.json), EMA weights, on `device`."""
    model_dir = Path(model_dir)
    meta_path = model_dir / "model.json"
    if not meta_path.is_file():
        raise BevbuildError("no trained model here (model.json); run `bevbuild train`", model_dir)
    ckpt = load_checkpoint(model_dir / "checkpoint.pt")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise BevbuildError(f"corrupt model.json ({exc})", meta_path) from None
    cfg = ModelConfig.from_dict(ckpt["config"])
    table = ckpt["ema"].get("embedding_table")
    model = HVAE(cfg, table)
    try:
        model.load_state_dict(ckpt["ema"])
    except RuntimeError as exc:
        raise BevbuildError(f"checkpoint does not fit its config ({exc})", model_dir) from None
    dev = pick_device(device)
    torch.set_flush_denormal(True)  # subnormal floats are 10x slower on a CPU (see train.py)
    # The checkpoint is the truth; model.json is its readable summary.
    meta |= {"model_hash": ckpt["model_hash"], "step": ckpt["step"], "dataset": ckpt["dataset"]}
    return Predictor(model.to(dev), meta, dev, model_dir)
