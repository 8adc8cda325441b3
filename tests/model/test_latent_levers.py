"""The training options that make the latents carry what x does not show: `region_dropout`
blanks sectors of x in training (only there), `pm_stop_gradient` keeps the posterior-matching KL
from training the oracle side, and `condition_max_res` conditions the coarse blocks only."""

from __future__ import annotations

import math

import pytest
import torch

from bevbuild.errors import BevbuildError
from bevbuild.model.config import TINY
from bevbuild.model.vdvae import HVAE, REGION_SECTORS, BatchNoise


def _maps(b: int = 2, seed: int = 1, size: int = 16):
    g = torch.Generator().manual_seed(seed)
    x = torch.nn.functional.normalize(torch.randn(b, TINY.dim, size, size, generator=g), dim=1)
    xs = torch.nn.functional.normalize(torch.randn(b, TINY.dim, size, size, generator=g), dim=1)
    return x, xs


def test_region_dropout_blanks_sectors_beyond_a_range_in_training_only():
    torch.manual_seed(0)
    model = HVAE(TINY.replace(region_dropout=0.5)).train()
    b, size = 200, 32
    x = torch.ones(b, 3, size, size)
    gen = torch.Generator().manual_seed(3)
    out = model._region_dropped(x, BatchNoise(gen, b))
    blank = out[:, 0] == 0
    assert torch.equal(blank, (out == 0).all(1))  # a cell is blanked in every channel
    assert ((out == 0) | (out == x)).all()
    hit = blank.flatten(1).any(1).float().mean().item()
    assert abs(hit - (1 - 0.5**REGION_SECTORS)) < 0.1  # each sector with probability p
    # A blanked cell's whole ray outwards is blanked: sectors beyond a range, about the centre.
    c = (size - 1) / 2
    for i in range(0, b, 7):
        for y, x_ in blank[i].nonzero().tolist():
            r = math.hypot(y - c, x_ - c)
            assert r > 0.1 * size / 2
            # offsets from the centre are half-integers: three times one is a cell on the ray
            far_y, far_x = int(c + (y - c) * 3), int(c + (x_ - c) * 3)
            if 0 <= far_y < size and 0 <= far_x < size:
                assert blank[i, far_y, far_x]
    # DDP: the rows 50..99 of the batch lose the same sectors in a process holding only them
    gen.manual_seed(3)
    part = model._region_dropped(x[50:100], BatchNoise(gen, b, 50))
    assert torch.equal(part, out[50:100])
    model.eval()
    assert model._region_dropped(x, BatchNoise(gen, b)) is x


def test_region_dropout_changes_the_loss_not_the_draws():
    torch.manual_seed(0)
    plain = HVAE(TINY)
    dropping = HVAE(TINY.replace(region_dropout=0.9))
    dropping.load_state_dict(plain.state_dict())
    x, xs = _maps(b=4)
    losses = [
        m.train().loss(x, xs, noise=BatchNoise(torch.Generator().manual_seed(1), 4)).loss
        for m in (plain, dropping)
    ]
    assert not torch.allclose(*losses)
    draws = []
    for m in (plain, dropping):
        torch.manual_seed(7)
        draws.append(m.eval().sample(x, 2))
    assert torch.equal(*draws)


@pytest.mark.parametrize("stop", [False, True])
def test_pm_stop_gradient_keeps_the_matching_kl_off_the_oracle(stop):
    torch.manual_seed(0)
    model = HVAE(TINY.replace(pm_stop_gradient=stop))
    x, xs = _maps()
    model.loss(x, xs).kl_pm.backward()
    oracle = [p.grad for p in model.encoder.parameters()]
    oracle += [p.grad for blk in model.decoder.blocks for p in blk.posterior.parameters()]
    matching = [p.grad for p in model.encoder_pm.parameters()]
    moved = any(g is not None and g.abs().sum() > 0 for g in oracle)
    assert moved is not stop
    assert any(g is not None and g.abs().sum() > 0 for g in matching)


def test_pm_stop_gradient_keeps_every_value():
    torch.manual_seed(0)
    plain = HVAE(TINY)
    stopped = HVAE(TINY.replace(pm_stop_gradient=True))
    stopped.load_state_dict(plain.state_dict())
    x, xs = _maps()
    terms = []
    for m in (plain, stopped):
        torch.manual_seed(5)
        terms.append(m.loss(x, xs).as_floats())
    assert terms[0] == terms[1]


def test_condition_max_res_conditions_the_coarse_blocks_only():
    torch.manual_seed(0)
    model = HVAE(TINY.replace(condition_decoder=True, condition_max_res=4))
    kept = {b.res for b in model.decoder.blocks if b.cond is not None}
    assert kept == {1, 4}
    x, xs = _maps()
    model.loss(x, xs).loss.backward()  # trains; sampling and unconditional draws still run
    assert model.sample(x, 2).shape == (2, 2, TINY.dim, 16, 16)
    assert model.unconditional(2).shape == (2, TINY.dim, 16, 16)


def test_region_dropout_is_checked():
    with pytest.raises(BevbuildError, match="region_dropout"):
        TINY.replace(region_dropout=1.0)
