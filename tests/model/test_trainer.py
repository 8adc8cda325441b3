"""The trainer's CPU speed levers (channels_last, fused AdamW) train the same model as NCHW
with foreach AdamW, to float rounding, and leave the model's hash independent of layout."""

from __future__ import annotations

import copy
import types

import pytest
import torch
import torch.nn.functional as F

from bevbuild.model.checkpoint import state_hash
from bevbuild.model.config import TINY
from bevbuild.model.trainer import _build
from bevbuild.model.vdvae import BatchNoise

pytestmark = pytest.mark.usefixtures("model_one_thread")


def _counts(b: int, h: int, table: torch.Tensor, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 4, (b, table.shape[0], h, h), generator=g).float()
    counts *= (torch.rand(b, 1, h, h, generator=g) > 0.3).float()
    norm = torch.einsum("bchw,cd->bdhw", counts, table).norm(dim=1, keepdim=True)
    return torch.where(norm > 0, counts / norm.clamp_min(1e-12), 0.0)


def _train(model, opt, batches, layout) -> list[float]:
    losses = []
    for step, (present, future) in enumerate(batches):
        gen = torch.Generator().manual_seed(step)
        present, future = (t.contiguous(memory_format=layout) for t in (present, future))
        terms = model.loss(present, future, 1.0, BatchNoise(gen, present.shape[0]))
        opt.zero_grad(set_to_none=True)
        terms.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), TINY.grad_clip, foreach=True)
        opt.step()
        losses.append(float(terms.loss.detach()))
    return losses


def test_channels_last_and_fused_adamw_train_as_nchw_and_foreach():
    cfg = TINY
    table = F.normalize(torch.randn(7, cfg.dim, generator=torch.Generator().manual_seed(1)), dim=1)
    dataset = types.SimpleNamespace(mode="counts", embedding_table=table)
    torch.manual_seed(0)
    model, _, opt = _build(cfg, dataset, torch.device("cpu"), fresh=False)
    conv = model.decoder.blocks[-1].resnet.c2.weight
    assert conv.is_contiguous(memory_format=torch.channels_last)
    assert opt.defaults["fused"]
    reference = copy.deepcopy(model).to(memory_format=torch.contiguous_format)
    ref_opt = torch.optim.AdamW(
        reference.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=cfg.adam_betas,
        foreach=True,
    )  # fmt: skip
    assert state_hash(model.state_dict()) == state_hash(reference.state_dict())
    batches = [
        (_counts(4, cfg.image_size, table, 2 * s), _counts(4, cfg.image_size, table, 2 * s + 1))
        for s in range(5)
    ]
    fast = _train(model, opt, batches, torch.channels_last)
    slow = _train(reference, ref_opt, batches, torch.contiguous_format)
    assert fast == pytest.approx(slow, rel=1e-4)
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-5)
