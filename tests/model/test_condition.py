"""`condition_decoder`: every decoder block adds a 1x1 map of the posterior-matching encoder's
activation (what x shows). It starts at zero, so a new conditioned model is the paper's model
with the same weights; training reaches it; every sampling path feeds it."""

from __future__ import annotations

import pytest
import torch

from bevbuild.model.config import TINY
from bevbuild.model.vdvae import HVAE


def _pair(seed: int = 0):
    torch.manual_seed(seed)
    plain = HVAE(TINY)
    cond = HVAE(TINY.replace(condition_decoder=True))
    missing, unexpected = cond.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(".cond." in k for k in missing)
    return plain, cond


def _maps(b: int = 2, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.nn.functional.normalize(torch.randn(b, TINY.dim, 16, 16, generator=g), dim=1)
    xs = torch.nn.functional.normalize(torch.randn(b, TINY.dim, 16, 16, generator=g), dim=1)
    x[:, :, :4] = 0  # unobserved rows
    return x, xs


def test_a_new_conditioned_model_is_the_paper_model():
    plain, cond = _pair()
    x, xs = _maps()
    for model in (plain, cond):
        torch.manual_seed(5)
        model.terms = model.loss(x, xs)
    assert torch.allclose(plain.terms.loss, cond.terms.loss)
    for fn in ("sample", "reconstruct"):
        outs = []
        for model in (plain, cond):
            torch.manual_seed(7)
            outs.append(model.sample(x, 3) if fn == "sample" else model.reconstruct(xs))
        assert torch.allclose(*outs, atol=1e-6)


def test_the_reconstruction_loss_trains_the_conditioning_and_draws_read_it():
    _, cond = _pair()
    x, xs = _maps()
    cond.loss(x, xs).loss.backward()
    grads = [b.cond.weight.grad for b in cond.decoder.blocks]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    with torch.no_grad():  # once trained, x reaches the draws through the conditioning
        for b in cond.decoder.blocks:
            b.cond.weight.normal_(0, 0.5)
    for block in cond.decoder.blocks:  # latents from the prior: only `cond` reads x
        block.posterior_pm = None
    torch.manual_seed(3)
    a = cond.decoder(2, None, None, "prior", cond=cond.encoder_pm(x))[0]
    torch.manual_seed(3)
    b = cond.decoder(2, None, None, "prior", cond=cond.encoder_pm(torch.zeros_like(x)))[0]
    assert not torch.allclose(a, b)
    u = cond.unconditional(2)  # conditioned on an empty map
    assert u.shape == (2, TINY.dim, 16, 16)
    assert torch.allclose(u.norm(dim=1), torch.ones(2, 16, 16), atol=1e-4)


def test_a_conditioned_block_without_x_is_an_error():
    _, cond = _pair()
    with pytest.raises(ValueError, match="needs the encoding of x"):
        cond.decoder(1, None, None, "prior")
