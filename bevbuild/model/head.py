"""The model's 1x1 output head x̂ = normalise(W h + b), computed in its K feature channels.

Everything scored or trained of x̂ is linear in it up to its norm, so with y = W h + b a dot
product with a vector v is v·y = (vW)·h + v·b, and |y|² = hᵀ(WᵀW)h + 2(Wᵀb)·h + b·b. The
(D, H, W) maps are never formed: training's cosine to x* (`head_cosine_map`, used by the loss)
and the benchmark's scores of a draw (`benchmark/scoring.py`, HeadDraws) are both made of
`head_dots` and `head_inverse_norm`. Inputs are float32; h is (N, K, H, W), W (D, K), b (D,).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

NORM_EPS = 1e-6  # x̂ = y / max(|y|, eps), as torch.nn.functional.normalize


def head_maps(h: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """(N, D, H, W) x̂ itself (for figures; scores use the functions below)."""
    return F.normalize(F.conv2d(h, w[:, :, None, None], b), dim=1, eps=NORM_EPS)


def head_dots(h: Tensor, w: Tensor, b: Tensor, vectors: Tensor) -> Tensor:
    """(N, R, H, W) v·y for each row v of `vectors` (R, D): a 1x1 convolution of h."""
    return F.conv2d(h, (vectors @ w)[:, :, None, None], vectors @ b)


def head_inverse_norm(h: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """(N, H, W) 1 / max(|y|, NORM_EPS), |y|² from the (K, K) Gram matrix WᵀW."""
    gram = F.conv2d(h, (w.t() @ w)[:, :, None, None], 2.0 * (w.t() @ b))
    sq_norm = (h * gram).sum(1) + b @ b
    return sq_norm.clamp_min(NORM_EPS**2).rsqrt()


def head_cosine_map(
    features: Tensor,
    weight: Tensor,
    bias: Tensor,
    target: Tensor,
    embedding_table: Tensor | None = None,
) -> Tensor:
    """(B, H, W) cos(x̂, x*) for x̂ = normalise(W h + b), without forming the D-channel x̂.

    With t = Eᵀs (counts) or t = x* (dense): x̂·t = ((W h)·t + b·t) / |y|. On counts the
    first term is ((E W) h + E b)·s: C·width work per cell instead of D·(width + C), and no
    (B, D, H, W) tensor at all (about 50x faster for the `small` head on a CPU)."""
    h = features.float()
    w = weight.float().flatten(1)  # (D, width)
    b = bias.float()
    target = target.float()
    if embedding_table is not None:
        num = (head_dots(h, w, b, embedding_table.float()) * target).sum(1)
    else:
        projected = F.conv2d(target, w.t()[:, :, None, None])  # Wᵀx*: (B, width, H, W)
        num = (h * projected).sum(1) + torch.einsum("d,bdhw->bhw", b, target)
    return num * head_inverse_norm(h, w, b)
