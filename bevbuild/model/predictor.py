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
from .checkpoint import checkpoint_path, load_checkpoint, load_weights
from .config import ModelConfig
from .device import autocast, flush_denormals, pick_device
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
        _check_input(present, self.in_channels, self.input_mode, self)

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


def _check_input(x: Tensor, channels: int, kind: str, p: Predictor) -> None:
    """x must be (B, channels, grid, grid): a one-line error naming the model otherwise."""
    want = (channels, p.grid_size, p.grid_size)
    if x.ndim != 4 or tuple(x.shape[1:]) != want:
        raise BevbuildError(
            f"input of shape {tuple(x.shape)}; this model reads (B, {want[0]}, {want[1]},"
            f" {want[2]}) {kind} maps (downsample {p.downsample})",
            p.model_dir,
        )


class HVAEPredictor:
    """A trained HVAE as a benchmark predictor (docs/benchmarking-your-model.md): `sample(x,
    n)` reads dense (B, D, H, W) maps at the model's resolution, whatever the model was
    trained on (a counts model's first convolution is the same on dense maps), and
    `downsample` is the pooling it was trained at. `sample_head` is the protocol's optional
    fast path: the draws before their 1x1 head, so scores skip the D-channel maps."""

    def __init__(self, predictor: Predictor, temperature: float = 1.0):
        self.predictor = predictor
        self.temperature = float(temperature)  # of the posterior-matching noise
        self.device = predictor.device
        self.downsample = predictor.downsample
        self.dim = predictor.dim  # checked against the dataset before any draw
        self.grid_size = predictor.grid_size  # after pooling by `downsample`
        self.model = predictor.model

    def _check(self, x: Tensor) -> None:
        _check_input(x, self.predictor.dim, "dense", self.predictor)

    @torch.inference_mode()
    def sample_head(self, x: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
        """Features h (B, n, width, H, W) and the head's W (D, width), b (D,): draws are
        normalise(W h + b)."""
        self._check(x)
        with autocast(self.device):
            x = x.to(self.device, torch.float32)
            h = self.model.sample_features(x, n, dense=True, temperature=self.temperature)
        head = self.model.decoder.out
        return h.float(), head.weight.flatten(1).float(), head.bias.float()

    @torch.inference_mode()
    def sample(self, x: Tensor, n: int) -> Tensor:
        """(B, n, D, H, W) float32 unit maps given dense x (B, D, H, W), on x's device."""
        h, _, _ = self.sample_head(x, n)
        maps = self.model.project(h.flatten(0, 1))
        return maps.view(*h.shape[:2], *maps.shape[1:]).float().to(x.device)

    def unconditional(self, n: int, temperature: float = 0.8) -> Tensor:
        """(n, D, H, W) maps drawn from the prior (the report's Figure 6)."""
        return self.predictor.unconditional(n, temperature)

    def identity(self) -> dict:
        p = self.predictor
        return {
            "kind": "bevbuild-hvae",
            "model": p.model_dir.name,
            "checkpoint_hash": p.model_hash,
            "step": p.step,
            "train_minutes": p.meta.get("train_minutes"),
            # the limit the model was trained to (None: a model.json from before it was kept)
            "train_limit": p.meta.get("train_limit"),
            "temperature": self.temperature,
        }


def load_predictor(model_dir: str | Path, device: str = "auto") -> Predictor:
    """The model in `model_dir` (checkpoint.pt + model.json), EMA weights, on `device`."""
    model_dir = Path(model_dir)
    meta_path = model_dir / "model.json"
    if not meta_path.is_file():
        raise BevbuildError("no trained model here (model.json); run `bevbuild train`", model_dir)
    ckpt = load_checkpoint(checkpoint_path(model_dir))
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise BevbuildError(f"corrupt model.json ({exc})", meta_path) from None
    cfg = ModelConfig.from_dict(ckpt["config"])
    table = ckpt["ema"].get("embedding_table")
    model = HVAE(cfg, table)
    load_weights(model, ckpt["ema"], checkpoint_path(model_dir), "checkpoint's EMA weights")
    dev = pick_device(device)
    flush_denormals()  # subnormal arithmetic is many times slower on a CPU
    # The checkpoint is the truth; model.json is its readable summary.
    meta |= {"model_hash": ckpt["model_hash"], "step": ckpt["step"], "dataset": ckpt["dataset"]}
    return Predictor(model.to(dev), meta, dev, model_dir)
