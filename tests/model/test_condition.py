"""`condition_decoder`: every decoder block adds a 1x1 map of the posterior-matching encoder's
activation (what x shows). It starts at zero, so a new conditioned model is the paper's model
with the same weights; training reaches it; every sampling path feeds it. `condition_dropout`
zeroes it for a random share of the training maps, and only there."""

from __future__ import annotations

import pytest
import torch

from bevbuild.errors import BevbuildError
from bevbuild.model.config import TINY
from bevbuild.model.vdvae import HVAE, BatchNoise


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


def _dropout_model(p: float = 0.5) -> HVAE:
    torch.manual_seed(0)
    model = HVAE(TINY.replace(condition_decoder=True, condition_dropout=p))
    with torch.no_grad():  # a trained conditioning, so that dropping it shows
        for b in model.decoder.blocks:
            b.cond.weight.normal_(0, 0.5)
    return model


def test_condition_dropout_zeroes_whole_maps_in_training_only():
    model = _dropout_model()
    x, _ = _maps(b=64)
    acts = model.encoder_pm(x)
    gen = torch.Generator().manual_seed(3)
    dropped = model._dropped(acts, BatchNoise(gen, 64))
    kept = [bool(dropped[16][i].abs().sum() > 0) for i in range(64)]
    assert 16 < sum(kept) < 48  # about half
    for r, a in acts.items():  # a map keeps, or loses, its conditioning at every block
        for i in range(64):
            assert torch.equal(dropped[r][i], a[i] if kept[i] else torch.zeros_like(a[i]))
    # DDP: a process holding rows 16..31 drops the same maps as one holding the whole batch
    gen.manual_seed(3)
    part = model._dropped({r: a[16:32] for r, a in acts.items()}, BatchNoise(gen, 64, 16))
    assert all(torch.equal(part[r], dropped[r][16:32]) for r in acts)
    model.eval()  # sampling and evaluation keep the conditioning
    assert model._dropped(acts, BatchNoise(gen, 64)) is acts


def test_condition_dropout_changes_training_only():
    plain, dropout = _dropout_model(0.0), _dropout_model(0.5)
    dropout.load_state_dict(plain.state_dict())
    x, xs = _maps(b=8)
    draws = []
    for model in (plain, dropout):
        model.eval()
        torch.manual_seed(7)
        draws.append(model.sample(x, 2))
    assert torch.equal(*draws)
    losses = []
    for model in (plain, dropout):
        model.train()
        losses.append(model.loss(x, xs, noise=BatchNoise(torch.Generator().manual_seed(1), 8)))
    assert not torch.allclose(losses[0].loss, losses[1].loss)
    losses[1].loss.backward()
    assert all(b.cond.weight.grad.abs().sum() > 0 for b in dropout.decoder.blocks)


@pytest.mark.parametrize("cond, p", [(False, 0.5), (True, 1.0), (True, -0.1)])
def test_condition_dropout_is_checked(cond, p):
    with pytest.raises(BevbuildError, match="condition_dropout"):
        TINY.replace(condition_decoder=cond, condition_dropout=p)
