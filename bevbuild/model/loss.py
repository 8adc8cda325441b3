"""The training objective (paper eqs. 28-32; docs/model.md, "Loss").

Per map: the masked mean over cells observed in x* of the cosine distance 1 - cos(x̂, x*)
(eq. 31: the negative log-likelihood of a unit-variance Gaussian on the sphere, up to a
constant), plus the KL of the oracle posterior to the prior (eq. 29) and the posterior-
matching KL of the oracle posterior to the posterior-matching posterior (eq. 30), each summed
over all latents and divided by the number of cells H·W. The batch loss is the mean over maps.

Unobserved cells of x* (zero vectors, or all-zero counts) contribute nothing: they are outside
the mask, and the prediction there is free.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


def gaussian_kl(mu1: Tensor, logsig1: Tensor, mu2: Tensor, logsig2: Tensor) -> Tensor:
    """Elementwise KL(N(mu1, sig1²) || N(mu2, sig2²)), computed in float32."""
    mu1, logsig1, mu2, logsig2 = (t.float() for t in (mu1, logsig1, mu2, logsig2))
    var_ratio = torch.exp(2.0 * (logsig1 - logsig2))
    mean_term = (mu1 - mu2).square() * torch.exp(-2.0 * logsig2)
    return 0.5 * (var_ratio + mean_term - 1.0) + (logsig2 - logsig1)


def observed_mask(target: Tensor) -> Tensor:
    """(B, H, W) bool: cells observed in a dense (B, D, H, W) or counts (B, C, H, W) map."""
    return target.abs().amax(dim=1) > 0


def cosine_similarity_map(
    prediction: Tensor, target: Tensor, embedding_table: Tensor | None = None
) -> Tensor:
    """(B, H, W) cos(x̂, x*) for unit x̂ (B, D, H, W). Dense targets are unit or zero cells;
    counts targets s (B, C, H, W) are scaled so Eᵀs is the unit cell, hence
    cos = x̂ · Eᵀs = (E x̂) · s."""
    prediction = prediction.float()
    target = target.float()
    if embedding_table is None:
        return (prediction * target).sum(1)
    projected = torch.einsum("cd,bdhw->bchw", embedding_table.float(), prediction)
    return (projected * target).sum(1)


def masked_mean(values: Tensor, mask: Tensor, weights: Tensor | None = None) -> Tensor:
    """(B,) mean of (B, H, W) values over the mask, weighted per cell by `weights`
    (B, H, W) when given; 0 where a map has no masked cell."""
    mask = mask.float()
    if weights is not None:
        mask = mask * weights.float()
        return (values * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1e-12)
    return (values * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1.0)


def class_frequencies(maps) -> Tensor:
    """(C,) share of observed cells per class over (B, C, H, W) count maps (scaled or not):
    each observed cell counts once, split over its classes by their share of its points."""
    maps = maps.float()
    total = maps.sum(1, keepdim=True)
    share = torch.where(total > 0, maps / total.clamp_min(1e-12), 0.0)
    freq = share.sum(dim=(0, 2, 3))
    return freq / freq.sum().clamp_min(1e-12)


def balanced_class_weights(freq: Tensor, power: float, max_ratio: float = 100.0) -> Tensor:
    """(C,) weights freq^-power, capped at `max_ratio` times the smallest, scaled so that the
    mean weight of a cell (weights averaged by `freq`) is 1. Absent classes get the cap."""
    freq = freq.float()
    present = freq > 0
    w = torch.ones_like(freq)
    if present.any():
        w = torch.where(present, freq.clamp_min(1e-12) ** -power, 0.0)
        w = torch.where(present, w, w[present].max())
        w = w.clamp_max(w[present].min() * max_ratio)
        w = w / (freq * w).sum().clamp_min(1e-12)
    return w


def cell_class_weights(counts: Tensor, class_weights: Tensor) -> Tensor:
    """(B, H, W) weight of each cell of (B, C, H, W) count maps: its classes' weights
    averaged by their share of its points (0 for unobserved cells)."""
    counts = counts.float()
    total = counts.sum(1)
    weighted = torch.einsum("bchw,c->bhw", counts, class_weights.float())
    return torch.where(total > 0, weighted / total.clamp_min(1e-12), 0.0)


def masked_cosine_distance(
    prediction: Tensor, target: Tensor, embedding_table: Tensor | None = None
) -> Tensor:
    """(B,) mean over cells observed in x* of 1 - cos(x̂, x*); 0 for a map with none."""
    cos = cosine_similarity_map(prediction, target, embedding_table)
    return masked_mean(1.0 - cos, observed_mask(target))


@dataclass
class LossTerms:
    loss: Tensor  # scalar to minimise: cos + kl_prior + kl_pm (see `hvae_loss` for guards)
    elbo: Tensor  # scalar: cos + kl_prior (the negative ELBO per cell, eq. 32)
    cos_distance: Tensor  # scalar
    kl_prior: Tensor  # scalar, nats per cell
    kl_pm: Tensor  # scalar, nats per cell

    def as_floats(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in vars(self).items()}


def hvae_loss(
    cos_distance: Tensor,
    kl_prior: Tensor,
    kl_pm: Tensor,
    cells: int,
    kl_weight: float = 1.0,
    free_bits: float = 0.0,
    batch_mean: Callable[[Tensor], Tensor] | None = None,
) -> LossTerms:
    """The loss of one batch from its (B,) masked cosine distances and (B, K) KL sums over
    the latents of each of the K decoder blocks; `cells` = H·W.

    Two optional guards against posterior collapse (both off in the `paper` config):
    `kl_weight` scales both KL terms during a KL warm-up, and `free_bits` (nats per block
    and map) leaves a block's batch-mean prior KL below it unpenalised (Kingma et al. 2016).
    The logged KL terms are always the true ones.

    Under DDP each process holds a slice of the batch and `batch_mean` averages a tensor over
    the slices. Free bits then decide which blocks are clamped on the whole batch's mean KL,
    so that the processes' losses (and gradients), averaged, are those of the whole batch:
    max(m, f) is m where m ≥ f, else the constant f, and m is the mean of the slices' means."""
    cos = cos_distance.float().mean()
    kl_prior, kl_pm = kl_prior.float(), kl_pm.float()
    klp = kl_prior.sum(1).mean() / cells
    klm = kl_pm.sum(1).mean() / cells
    penalised = klp
    if free_bits > 0:
        block_kl = kl_prior.mean(0)  # (K,) this batch's (or slice's) mean KL per block
        whole = block_kl.detach() if batch_mean is None else batch_mean(block_kl.detach())
        # = block_kl.clamp_min(free_bits) on the whole batch, values and gradients alike.
        penalised = torch.where(whole >= free_bits, block_kl, free_bits).sum() / cells
    loss = cos + kl_weight * (penalised + klm)
    return LossTerms(loss=loss, elbo=cos + klp, cos_distance=cos, kl_prior=klp, kl_pm=klm)
