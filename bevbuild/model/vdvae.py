"""The reference HVAE: VDVAE (Child 2021) with a posterior-matching encoder (paper §4, Fig. 3).

Two encoders of the same structure read the maps: the oracle encoder reads x* (past->future),
the posterior-matching encoder reads x (past->present). A single top-down decoder runs from
the coarsest resolution to the map resolution; each of its blocks holds a prior head
p(z_k | z_>k), an oracle posterior head q(z_k | z_>k, x*) and a posterior-matching head
q_pm(z_k | z_>k, x), all diagonal Gaussians over `zdim` latent channels at the block's
resolution. The output is a 1x1 convolution to D channels followed by L2 normalisation, so
every output cell is a unit embedding.

Inputs come dense, (B, D, H, W), or as scaled class counts, (B, C, H, W) with
`einsum("bchw,cd->bdhw", counts, E)` the dense map. The encoders' first convolution is linear
in its input, so on counts it runs with its kernel composed with E: the same result, D/C times
cheaper (see `FirstConv`).

Training draws the oracle latents' noise from a `BatchNoise` when given one: the noise of the
whole (global) batch from a generator, of which a process keeps its own rows, so a batch split
over DDP processes gets the noise it would get in a single process.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import DecoderLayer, ModelConfig
from .head import NORM_EPS, head_cosine_map
from .loss import (
    LossTerms,
    cell_class_weights,
    gaussian_kl,
    hvae_loss,
    masked_mean,
    observed_mask,
)

REGION_SECTORS = 2  # sectors a map may lose to `region_dropout`


class BatchNoise:
    """Standard-normal noise for rows `start ... start + b - 1` of a batch of `batch` maps.

    Each call draws the noise of the whole batch from `generator` and keeps the caller's `b`
    rows (b = the first dimension of `like`), so processes that each hold a slice of the batch
    together get exactly the noise one process holding all of it would."""

    def __init__(self, generator: torch.Generator, batch: int, start: int = 0):
        self.generator, self.batch, self.start = generator, batch, start

    def __call__(self, like: Tensor) -> Tensor:
        full = torch.randn(
            (self.batch, *like.shape[1:]),
            generator=self.generator,
            dtype=like.dtype,
            device=like.device,
        )
        return full[self.start : self.start + like.shape[0]]


Noise = Callable[[Tensor], Tensor]  # standard-normal noise shaped like its argument


def _conv(cin: int, cout: int, k: int, scale: float = 1.0, zero: bool = False) -> nn.Conv2d:
    conv = nn.Conv2d(cin, cout, k, padding=k // 2)
    if zero:
        nn.init.zeros_(conv.weight)
        nn.init.zeros_(conv.bias)
    elif scale != 1.0:
        with torch.no_grad():
            conv.weight.mul_(scale)
    return conv


class Block(nn.Module):
    """Residual bottleneck block: GELU then conv 1x1 (in->mid), 3x3, 3x3 (mid->mid), 1x1
    (mid->out); the 3x3s become 1x1 at resolutions of 2 and below. `last_scale` shrinks the
    last layer's initial weights (1/sqrt(depth) in VDVAE) so deep stacks start near identity;
    `zero_last` starts it at zero."""

    def __init__(
        self,
        cin: int,
        mid: int,
        cout: int,
        *,
        residual: bool,
        use_3x3: bool,
        down: int | None = None,
        last_scale: float = 1.0,
        zero_last: bool = False,
    ):
        super().__init__()
        k = 3 if use_3x3 else 1
        self.residual = residual
        self.down = down
        self.c1 = _conv(cin, mid, 1)
        self.c2 = _conv(mid, mid, k)
        self.c3 = _conv(mid, mid, k)
        self.c4 = _conv(mid, cout, 1, scale=last_scale, zero=zero_last)

    def forward(self, x: Tensor) -> Tensor:
        h = self.c1(F.gelu(x))
        h = self.c2(F.gelu(h))
        h = self.c3(F.gelu(h))
        h = self.c4(F.gelu(h))
        out = x + h if self.residual else h
        if self.down:
            out = F.avg_pool2d(out, self.down)
        return out


class FirstConv(nn.Module):
    """3x3 convolution from D input channels. On counts input (B, C, H, W) with the table E
    (C, D) it convolves with the kernel W·Eᵀ (width, C, 3, 3): conv(Eᵀs, W) = conv(s, W·Eᵀ)
    because convolution is linear and zero padding maps to zero padding."""

    def __init__(self, dim: int, width: int):
        super().__init__()
        self.conv = nn.Conv2d(dim, width, 3, padding=1)

    def forward(self, x: Tensor, embedding_table: Tensor | None = None) -> Tensor:
        if embedding_table is None:
            return self.conv(x)
        weight = torch.einsum("wdij,cd->wcij", self.conv.weight, embedding_table)
        return F.conv2d(x, weight, self.conv.bias, padding=1)


class Encoder(nn.Module):
    """Bottom-up encoder per the block string; returns the last activation at each resolution."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        widths = cfg.widths
        layers = cfg.encoder_layers
        scale = math.sqrt(1.0 / len(layers))
        self.first = FirstConv(cfg.dim, widths[cfg.image_size])
        self.blocks = nn.ModuleList()
        self.adapt = nn.ModuleDict()  # 1x1 width changes between resolutions
        for layer in layers:
            w = widths[layer.res]
            mid = max(1, int(w * cfg.bottleneck_multiple))
            self.blocks.append(
                Block(
                    w, mid, w, residual=True, use_3x3=layer.res > 2, down=layer.down,
                    last_scale=scale,
                )
            )  # fmt: skip
            if layer.down:
                out_res = layer.res // layer.down
                if widths[out_res] != w:
                    self.adapt[str(out_res)] = _conv(w, widths[out_res], 1)

    def forward(self, x: Tensor, embedding_table: Tensor | None = None) -> dict[int, Tensor]:
        h = self.first(x, embedding_table)
        acts = {h.shape[-1]: h}
        for block in self.blocks:
            h = block(h)
            res = h.shape[-1]
            if block.down and str(res) in self.adapt:
                h = self.adapt[str(res)](h)
            acts[res] = h
        return acts


@dataclass
class BlockStats:
    kl_prior: Tensor | None  # (B,) KL(q_oracle || p) summed over the block's latents
    kl_pm: Tensor | None  # (B,) KL(q_oracle || q_pm)


class DecoderBlock(nn.Module):
    """One top-down block: prior head, oracle and posterior-matching posterior heads, the
    latent projection and a residual block."""

    def __init__(self, cfg: ModelConfig, layer: DecoderLayer, n_blocks: int):
        super().__init__()
        widths = cfg.widths
        w = widths[layer.res]
        mid = max(1, int(w * cfg.bottleneck_multiple))
        use_3x3 = layer.res > 2
        scale = math.sqrt(1.0 / n_blocks)
        self.res = layer.res
        self.mixin = layer.mixin
        self.zdim = cfg.zdim
        self.pm_stop_gradient = cfg.pm_stop_gradient
        z = cfg.zdim
        self.prior = Block(w, mid, 2 * z + w, residual=False, use_3x3=use_3x3, zero_last=True)
        self.posterior = Block(2 * w, mid, 2 * z, residual=False, use_3x3=use_3x3)
        self.posterior_pm = Block(2 * w, mid, 2 * z, residual=False, use_3x3=use_3x3)
        self.z_proj = _conv(z, w, 1, scale=scale)
        self.resnet = Block(w, mid, w, residual=True, use_3x3=use_3x3, last_scale=scale)
        self.mix = None
        if layer.mixin is not None and widths[layer.mixin] != w:
            self.mix = _conv(widths[layer.mixin], w, 1)
        # `condition_decoder`: the posterior-matching encoder's activation at this resolution
        # (what x shows), mapped by a 1x1 convolution that starts at zero, joins the state.
        # `condition_max_res` keeps it to the coarse blocks, so that finer detail comes
        # through the latents.
        conditioned = cfg.condition_decoder and (
            not cfg.condition_max_res or layer.res <= cfg.condition_max_res
        )
        self.cond = _conv(w, w, 1, zero=True) if conditioned else None

    def _split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        return out[:, : self.zdim], out[:, self.zdim :]

    def forward(
        self,
        x: Tensor,
        act: Tensor | None,
        act_pm: Tensor | None,
        source: str,
        temperature: float,
        noise: Noise | None = None,
        cond: Tensor | None = None,
    ) -> tuple[Tensor, BlockStats]:
        """`source`: which distribution z is drawn from: "oracle" (training), "pm"
        (conditional sampling) or "prior" (unconditional); `temperature` scales the noise of
        "pm" and "prior" draws (1: the distribution as trained). `noise` draws
        the oracle latents' noise (default: torch's global RNG). `cond`: the posterior-
        matching encoder's activation, added first (through `self.cond`) in a conditioned
        decoder."""
        if self.cond is not None:
            if cond is None:
                raise ValueError("a conditioned decoder block needs the encoding of x")
            x = x + self.cond(cond)
        p = self.prior(x)
        zd = self.zdim
        p_mu, p_logsig, x_prior = p[:, :zd], p[:, zd : 2 * zd], p[:, 2 * zd :]
        x = x + x_prior
        kl_prior = kl_pm = None
        if source == "oracle":
            q_mu, q_logsig = self._split(self.posterior(torch.cat([x, act], 1)))
            eps = noise(q_mu) if noise is not None else torch.randn_like(q_mu)
            z = q_mu + torch.exp(q_logsig) * eps
            kl_prior = gaussian_kl(q_mu, q_logsig, p_mu, p_logsig).flatten(1).sum(1)
            if act_pm is not None:
                # `pm_stop_gradient`: eq. 30 trains the posterior-matching side only, so the
                # oracle posterior is free to carry what x does not show.
                sg = (lambda t: t.detach()) if self.pm_stop_gradient else (lambda t: t)
                m_mu, m_logsig = self._split(self.posterior_pm(torch.cat([sg(x), act_pm], 1)))
                kl_pm = gaussian_kl(sg(q_mu), sg(q_logsig), m_mu, m_logsig).flatten(1).sum(1)
        elif source == "pm":
            m_mu, m_logsig = self._split(self.posterior_pm(torch.cat([x, act_pm], 1)))
            z = m_mu + torch.exp(m_logsig) * torch.randn_like(m_mu) * temperature
        elif source == "prior":
            z = p_mu + torch.exp(p_logsig) * torch.randn_like(p_mu) * temperature
        else:
            raise ValueError(f"unknown latent source {source!r}")
        x = x + self.z_proj(z)
        x = self.resnet(x)
        return x, BlockStats(kl_prior, kl_pm)


class Decoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        widths = cfg.widths
        layers = cfg.decoder_layers
        self.image_size = cfg.image_size
        self.blocks = nn.ModuleList(DecoderBlock(cfg, layer, len(layers)) for layer in layers)
        resolutions = sorted({layer.res for layer in layers})
        # Learned per-resolution starting states (VDVAE's bias_xs).
        self.biases = nn.ParameterDict(
            {
                str(r): nn.Parameter(torch.zeros(1, widths[r], r, r))
                for r in resolutions
                if r <= cfg.no_bias_above
            }
        )
        self.widths = {r: widths[r] for r in resolutions}
        w = widths[cfg.image_size]
        self.gain = nn.Parameter(torch.ones(1, w, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, w, 1, 1))
        self.out = nn.Conv2d(w, cfg.dim, 1)

    def _start(self, res: int, batch: int, like: Tensor) -> Tensor:
        if str(res) in self.biases:
            return self.biases[str(res)].expand(batch, -1, -1, -1).to(like.dtype)
        return like.new_zeros(batch, self.widths[res], res, res)

    def forward(
        self,
        batch: int,
        acts: dict[int, Tensor] | None,
        acts_pm: dict[int, Tensor] | None,
        source: str,
        temperature: float = 1.0,
        noise: Noise | None = None,
        cond: dict[int, Tensor] | None = None,
    ) -> tuple[Tensor, list[BlockStats]]:
        """`cond`: the posterior-matching encoder's activations of x by resolution, which a
        conditioned decoder (`condition_decoder`) adds in every block."""
        like = next(self.parameters())
        states: dict[int, Tensor] = {}
        stats: list[BlockStats] = []
        for block in self.blocks:
            x = states.get(block.res)
            if x is None:
                x = self._start(block.res, batch, like)
            if block.mixin is not None:
                up = states[block.mixin]
                if block.mix is not None:
                    up = block.mix(up)
                x = x + F.interpolate(up, scale_factor=block.res // block.mixin, mode="nearest")
            act = acts[block.res] if acts is not None else None
            act_pm = acts_pm[block.res] if acts_pm is not None else None
            c = cond[block.res] if cond is not None else None
            x, s = block(x, act, act_pm, source, temperature, noise, c)
            states[block.res] = x
            stats.append(s)
        return states[self.image_size] * self.gain + self.bias, stats

    def project(self, features: Tensor) -> Tensor:
        """Output cells: the 1x1 convolution to D channels, then L2 normalisation."""
        return F.normalize(self.out(features), dim=1, eps=NORM_EPS)


@dataclass
class ForwardOutput:
    features: Tensor  # (B, width, H, W) decoder output before the 1x1 head
    kl_prior_blocks: Tensor  # (B, K) KL(q_oracle || p) of each decoder block
    kl_pm_blocks: Tensor  # (B, K) KL(q_oracle || q_pm) of each decoder block

    @property
    def kl_prior(self) -> Tensor:  # (B,) summed over blocks (eq. 29)
        return self.kl_prior_blocks.sum(1)

    @property
    def kl_pm(self) -> Tensor:  # (B,) summed over blocks (eq. 30)
        return self.kl_pm_blocks.sum(1)


class HVAE(nn.Module):
    """VDVAE with a posterior-matching encoder. `embedding_table` (C, D) is set for models
    trained on counts datasets: inputs and targets are then (B, C, H, W) scaled counts."""

    def __init__(self, cfg: ModelConfig, embedding_table: Tensor | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)  # oracle: reads x*
        self.encoder_pm = Encoder(cfg)  # posterior matching: reads x
        self.decoder = Decoder(cfg)
        if embedding_table is not None:
            embedding_table = torch.as_tensor(embedding_table, dtype=torch.float32)
            if embedding_table.ndim != 2 or embedding_table.shape[1] != cfg.dim:
                raise ValueError(f"embedding table {tuple(embedding_table.shape)} is not (C, D)")
        self.register_buffer("embedding_table", embedding_table, persistent=True)
        # Per-class weights of the cosine term (`class_balance`); set by training from the
        # dataset's class frequencies and carried in the checkpoint.
        weights = None
        if cfg.class_balance > 0:
            if embedding_table is None:
                raise ValueError("class_balance needs a counts dataset (class labels per cell)")
            weights = torch.ones(embedding_table.shape[0])
        self.register_buffer("class_weights", weights, persistent=True)

    @property
    def input_mode(self) -> str:
        return "counts" if self.embedding_table is not None else "dense"

    @property
    def in_channels(self) -> int:
        et = self.embedding_table
        return self.cfg.dim if et is None else et.shape[0]

    def forward(self, present: Tensor, future: Tensor, noise: Noise | None = None) -> ForwardOutput:
        """Training pass: z from the oracle posterior of x*, with both KL terms."""
        acts = self.encoder(future, self.embedding_table)
        present = self._region_dropped(present, noise)
        acts_pm = self.encoder_pm(present, self.embedding_table)
        cond = self._dropped(self._cond(acts_pm), noise)
        features, stats = self.decoder(
            future.shape[0], acts, acts_pm, "oracle", noise=noise, cond=cond
        )
        kl_prior = torch.stack([s.kl_prior for s in stats], 1)
        kl_pm = torch.stack([s.kl_pm for s in stats], 1)
        return ForwardOutput(features, kl_prior, kl_pm)

    def loss(
        self,
        present: Tensor,
        future: Tensor,
        kl_weight: float = 1.0,
        noise: Noise | None = None,
        batch_mean: Callable[[Tensor], Tensor] | None = None,
    ) -> LossTerms:
        """The training objective of a batch (see `loss.py`); the config's free bits.

        Under DDP this process holds a slice of the batch: `noise` gives it its rows of the
        batch's latent noise and `batch_mean` averages a tensor over the processes' slices
        (for free bits, which act on the whole batch's mean KL; see `hvae_loss`)."""
        out = self(present, future, noise)
        cos = head_cosine_map(
            out.features, self.decoder.out.weight, self.decoder.out.bias, future,
            self.embedding_table,
        )  # fmt: skip
        mask = observed_mask(future)
        if self.class_weights is not None:
            dist = masked_mean(1.0 - cos, mask, cell_class_weights(future, self.class_weights))
        else:
            dist = masked_mean(1.0 - cos, mask)
        cells = future.shape[-2] * future.shape[-1]
        return hvae_loss(
            dist, out.kl_prior_blocks, out.kl_pm_blocks, cells, kl_weight, self.cfg.free_bits,
            batch_mean=batch_mean,
        )  # fmt: skip

    def project(self, features: Tensor) -> Tensor:
        return self.decoder.project(features)

    def _cond(self, acts_pm: dict[int, Tensor] | None) -> dict[int, Tensor] | None:
        """What a conditioned decoder adds (the encoding of x); None for the paper's."""
        return acts_pm if self.cfg.condition_decoder else None

    def _dropped(self, cond: dict[int, Tensor] | None, noise: Noise | None):
        """`condition_dropout` in training: each map's conditioning zeroed (at every block)
        with that probability, so that the latents must carry what the decoder needs; its
        draw comes from `noise` (the step's latent noise, so DDP and resumes match)."""
        p = self.cfg.condition_dropout
        if cond is None or p <= 0 or not self.training:
            return cond
        like = cond[max(cond)][:, :1, :1, :1]
        eps = noise(like) if noise is not None else torch.randn_like(like)
        keep = (0.5 * (1 + torch.erf(eps / math.sqrt(2))) >= p).to(like.dtype)  # U(0,1) >= p
        return {r: a * keep for r, a in cond.items()}

    def _region_dropped(self, present: Tensor, noise: Noise | None) -> Tensor:
        """`region_dropout` in training: each of `REGION_SECTORS` sectors of a map (from a
        random range outwards, a random width, about the sensor at the centre) blanked in x
        with that probability, as an occlusion or the range limit hides it, so that the
        latents must carry what x does not show. The draws come from `noise`."""
        p = self.cfg.region_dropout
        if p <= 0 or not self.training:
            return present
        b, _, h, w = present.shape
        k = REGION_SECTORS
        like = present.new_zeros(b, 4 * k, 1, 1)
        eps = noise(like) if noise is not None else torch.randn_like(like)
        u = (0.5 * (1 + torch.erf(eps / math.sqrt(2)))).view(b, 4, k, 1, 1)  # U(0, 1)
        apply, centre, width, start = u.unbind(1)  # (B, k, 1, 1) each
        ys = torch.arange(h, dtype=present.dtype, device=present.device) - (h - 1) / 2
        xs = torch.arange(w, dtype=present.dtype, device=present.device) - (w - 1) / 2
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        angle, radius = torch.atan2(yy, xx), torch.sqrt(yy**2 + xx**2) / (min(h, w) / 2)
        off = torch.remainder(angle - (2 * centre - 1) * math.pi + math.pi, 2 * math.pi) - math.pi
        half = math.radians(10) + width * math.radians(35)  # widths 20-90 degrees
        inside = (off.abs() < half) & (radius > 0.1 + 0.5 * start) & (apply < p)
        keep = (~inside.any(1, keepdim=True)).to(present.dtype)  # (B, 1, H, W)
        return present * keep

    def _empty_x_acts(self, n: int) -> dict[int, Tensor] | None:
        """A conditioned decoder's encoding of a map with nothing observed (all zero), for
        draws that have no x: unconditional ones."""
        if not self.cfg.condition_decoder:
            return None
        like = next(self.parameters())
        s = self.cfg.image_size
        empty = like.new_zeros(1, self.in_channels, s, s)
        acts = self.encoder_pm(empty, self.embedding_table)
        return {r: a.expand(n, -1, -1, -1) for r, a in acts.items()}

    def reconstruct(self, future: Tensor, present: Tensor | None = None) -> Tensor:
        """x̂* decoded from the oracle posterior of x* (a diagnostic: the upper bound); a
        conditioned decoder also reads `present` (nothing observed when not given)."""
        acts = self.encoder(future, self.embedding_table)
        b = future.shape[0]
        if present is None:
            cond = self._empty_x_acts(b)
        else:
            cond = self._cond(self.encoder_pm(present, self.embedding_table))
        return self.project(self.decoder(b, acts, None, "oracle", cond=cond)[0])

    def sample(self, present: Tensor, n: int = 1) -> Tensor:
        """(B, n, D, H, W): n draws per map from the posterior-matching encoder, in one
        batched decoder pass (the encoder runs once per map)."""
        features = self.sample_features(present, n)
        pred = self.project(features.flatten(0, 1))
        return pred.view(*features.shape[:2], *pred.shape[1:])

    def sample_features(
        self, present: Tensor, n: int = 1, dense: bool = False, temperature: float = 1.0
    ) -> Tensor:
        """(B, n, width, H, W): the decoder features of `sample`'s draws, before the 1x1
        head (x̂ = normalise(W h + b) with W, b = self.decoder.out). `dense`: present is a
        (B, D, H, W) embedding map even for a counts model (the same first convolution).
        `temperature` scales the posterior-matching latents' noise (1: as trained)."""
        b = present.shape[0]
        acts_pm = self.encoder_pm(present, None if dense else self.embedding_table)
        acts_pm = {r: a.repeat_interleave(n, dim=0) for r, a in acts_pm.items()}
        cond = self._cond(acts_pm)
        features, _ = self.decoder(b * n, None, acts_pm, "pm", temperature, cond=cond)
        return features.view(b, n, *features.shape[1:])

    def unconditional(self, n: int, temperature: float = 0.8) -> Tensor:
        """(n, D, H, W) drawn from the prior, latents scaled by `temperature` (a conditioned
        decoder conditioned on a map with nothing observed)."""
        cond = self._empty_x_acts(n)
        return self.project(self.decoder(n, None, None, "prior", temperature, cond=cond)[0])


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
