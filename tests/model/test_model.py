"""The reference HVAE: configs, shapes, unit outputs, the loss and its mask, KL terms, the
counts path against the dense path, gradients into both encoders, and overfitting."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from fixtures.model import model_pairs, model_scaled, model_scene_counts, model_table

from bevbuild.errors import BevbuildError
from bevbuild.model.config import (
    CONFIGS,
    PAPER,
    TINY,
    get_config,
    parse_decoder,
    parse_encoder,
    parse_widths,
)
from bevbuild.model.head import head_cosine_map, head_dots, head_inverse_norm, head_maps
from bevbuild.model.loss import (
    cosine_similarity_map,
    gaussian_kl,
    hvae_loss,
    masked_cosine_distance,
)
from bevbuild.model.vdvae import HVAE, FirstConv, count_parameters

pytestmark = pytest.mark.usefixtures("model_one_thread")


def _batch(n=2, grid=16, mode="counts", seed=0):
    ds = model_pairs(n, grid, seed=seed, mode=mode)
    present = torch.stack([ds[i][0] for i in range(n)])
    future = torch.stack([ds[i][1] for i in range(n)])
    return ds, present, future


# ---- configs ----------------------------------------------------------------------------------


def test_block_strings_parse():
    enc = parse_encoder("16x2,16d2,8x1,8d4,2x1")
    assert [(layer.res, layer.down) for layer in enc] == [
        (16, None), (16, None), (16, 2), (8, None), (8, 4), (2, None)
    ]  # fmt: skip
    dec = parse_decoder("1x2,4m1,4x1")
    assert [(layer.res, layer.mixin) for layer in dec] == [(1, None), (1, None), (4, 1), (4, None)]
    widths = parse_widths("4:512,1:64", 32)
    assert widths[4] == 512 and widths[1] == 64 and widths[16] == 32
    for bad in ("16y2", "16d3", "x2"):
        with pytest.raises(ValueError):
            parse_encoder(bad)
    with pytest.raises(ValueError):
        parse_decoder("4m3")


def test_paper_config_is_ov_bev256():
    assert (PAPER.image_size, PAPER.dim, PAPER.width, PAPER.zdim) == (256, 768, 256, 16)
    assert PAPER.bottleneck_multiple == 0.25 and PAPER.no_bias_above == 256
    assert PAPER.enc_blocks == (
        "256x3,256d2,128x8,128d2,64x12,64d2,32x17,32d2,16x7,16d2,8x5,8d2,4x5,4d4,1x4"
    )
    assert PAPER.dec_blocks == (
        "1x2,4m1,4x3,8m4,8x4,16m8,16x9,32m16,32x21,64m32,64x13,128m64,128x7,256m128"
    )
    assert PAPER.custom_width == "256:256,128:256,64:256,32:256,16:256,8:256,4:512,1:512"
    assert (PAPER.batch_size, PAPER.lr, PAPER.weight_decay, PAPER.warmup_iters) == (
        2, 1.5e-4, 0.01, 100
    )  # fmt: skip
    assert (PAPER.ema_rate, PAPER.adam_betas, PAPER.grad_clip, PAPER.skip_threshold) == (
        0.999, (0.9, 0.9), 130.0, 180.0
    )  # fmt: skip
    assert PAPER.kl_warmup_iters == 0
    # 2+1+3+1+4+1+9+1+21+1+13+1+7+1 latent blocks; 3+1+8+1+...+4 encoder blocks.
    assert PAPER.num_latent_blocks == 66
    assert len(PAPER.encoder_layers) == 3 + 1 + 8 + 1 + 12 + 1 + 17 + 1 + 7 + 1 + 5 + 1 + 5 + 1 + 4


def test_config_round_trip_and_errors():
    for cfg in CONFIGS.values():
        assert type(cfg).from_dict(cfg.to_dict()) == cfg
    with pytest.raises(BevbuildError, match="unknown model config"):
        get_config("huge")
    with pytest.raises(BevbuildError, match="decoder ends"):
        TINY.replace(dec_blocks="1x1,4m1")
    with pytest.raises(BevbuildError, match="encoder block at 8"):
        TINY.replace(enc_blocks="8x1")


# ---- shapes and unit outputs ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_shapes_of_each_config(name):
    """Every config on its own map size: training pass, conditional and prior samples. The
    paper model is traced on the meta device (shapes only; 80M parameters, 256x256)."""
    cfg = get_config(name)
    c, h = 29, cfg.image_size
    device = torch.device("meta") if name == "paper" else torch.device("cpu")
    b = 2 if name == "tiny" else 1
    with device, torch.no_grad():
        model = HVAE(cfg, torch.randn(c, cfg.dim))
        x = torch.rand(b, c, h, h)
        out = model(x, x)
        terms = model.loss(x, x)
        draws = model.sample(x, 2)
        prior = model.unconditional(2)
    assert out.features.shape == (b, cfg.widths[h], h, h)
    assert out.kl_prior.shape == out.kl_pm.shape == (b,)
    assert terms.loss.shape == ()
    assert draws.shape == (b, 2, cfg.dim, h, h)
    assert prior.shape == (2, cfg.dim, h, h)
    if name == "paper":
        assert 60e6 < count_parameters(model) < 120e6


def test_outputs_have_unit_norm():
    torch.manual_seed(0)
    ds, present, future = _batch()
    model = HVAE(TINY, ds.embedding_table)
    with torch.no_grad():
        for out in (model.sample(present, 3), model.unconditional(3), model.reconstruct(future)):
            norms = out.norm(dim=-3)
            assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5)


def test_draws_are_batched_and_differ():
    torch.manual_seed(0)
    ds, present, _ = _batch()
    model = HVAE(TINY, ds.embedding_table)
    with torch.no_grad():
        draws = model.sample(present, 4)
    assert draws.shape == (2, 4, 384, 16, 16)
    assert not torch.allclose(draws[:, 0], draws[:, 1])
    # Lower temperature, less spread around the prior mean.
    torch.manual_seed(1)
    with torch.no_grad():
        cold = model.unconditional(4, temperature=0.0)
    assert torch.allclose(cold[0], cold[3], atol=1e-5)


# ---- loss -------------------------------------------------------------------------------------


def _reference_cosine_distance(pred: np.ndarray, future_dense: np.ndarray) -> np.ndarray:
    """Per map: mean over cells with a non-zero x* of 1 - <x̂, x*>, in numpy."""
    out = []
    for p, t in zip(pred, future_dense, strict=True):
        observed = np.linalg.norm(t, axis=0) > 0
        cos = (p * t).sum(0)
        out.append((1 - cos[observed]).mean())
    return np.array(out)


@pytest.mark.parametrize("mode", ["counts", "dense"])
def test_cosine_distance_matches_reference(mode):
    ds, _, future = _batch(mode=mode)
    table = ds.embedding_table if mode == "counts" else None
    pred = F.normalize(torch.randn(2, 384, 16, 16), dim=1)
    dense = future if mode == "dense" else torch.einsum("bchw,cd->bdhw", future, table)
    got = masked_cosine_distance(pred, future, table).numpy()
    np.testing.assert_allclose(got, _reference_cosine_distance(pred.numpy(), dense.numpy()), 1e-5)


@pytest.mark.parametrize("mode", ["counts", "dense"])
def test_loss_ignores_unobserved_cells(mode):
    """The reconstruction term only reads x̂ where x* is observed: replacing the prediction
    at unobserved cells, through the features the head reads, changes nothing."""
    torch.manual_seed(0)
    ds, _, future = _batch(mode=mode)
    table = ds.embedding_table if mode == "counts" else None
    head = torch.nn.Conv2d(16, 384, 1)
    features = torch.randn(2, 16, 16, 16, requires_grad=True)
    unobserved = future.abs().amax(1) == 0
    assert unobserved.any() and (~unobserved).any()

    def loss(f):
        cos = head_cosine_map(f, head.weight, head.bias, future, table)
        return ((1 - cos) * ~unobserved).flatten(1).sum(1) / (~unobserved).flatten(1).sum(1)

    changed = torch.where(unobserved[:, None], torch.randn_like(features) * 5, features)
    torch.testing.assert_close(loss(features), loss(changed))
    loss(features).sum().backward()
    assert features.grad.abs().amax(1)[unobserved].max() == 0
    assert features.grad.abs().amax(1)[~unobserved].max() > 0


def test_model_loss_equals_explicit_prediction_path():
    """The training loss (composed head, no D-channel x̂) equals the masked cosine distance
    of the projected unit prediction, for the same draws."""
    torch.manual_seed(0)
    ds, present, future = _batch()
    model = HVAE(TINY, ds.embedding_table)
    torch.manual_seed(5)
    terms = model.loss(present, future)
    torch.manual_seed(5)
    out = model(present, future)
    explicit = masked_cosine_distance(model.project(out.features), future, ds.embedding_table)
    torch.testing.assert_close(terms.cos_distance, explicit.mean(), atol=1e-5, rtol=1e-5)
    cells = 16 * 16
    torch.testing.assert_close(terms.kl_prior, out.kl_prior.mean() / cells)
    torch.testing.assert_close(terms.kl_pm, out.kl_pm.mean() / cells)
    torch.testing.assert_close(terms.loss, terms.cos_distance + terms.kl_prior + terms.kl_pm)


def test_head_cosine_equals_explicit_projection():
    torch.manual_seed(0)
    for mode in ("counts", "dense"):
        ds, _, future = _batch(mode=mode)
        table = ds.embedding_table if mode == "counts" else None
        head = torch.nn.Conv2d(16, 384, 1)
        h = torch.randn(2, 16, 16, 16)
        explicit = cosine_similarity_map(F.normalize(head(h), dim=1, eps=1e-6), future, table)
        fast = head_cosine_map(h, head.weight, head.bias, future, table)
        torch.testing.assert_close(fast, explicit, atol=1e-5, rtol=1e-4)


@torch.no_grad()
def test_head_dots_and_inverse_norm_are_those_of_the_formed_maps():
    """The head math the benchmark scores draws with (HeadDraws), against forming y = W h + b."""
    torch.manual_seed(1)
    head = torch.nn.Conv2d(16, 384, 1)
    h = torch.randn(3, 16, 8, 8)
    w, b = head.weight.flatten(1), head.bias
    y = head(h)
    vectors = torch.randn(5, 384)
    dots = torch.einsum("rd,ndhw->nrhw", vectors, y)
    torch.testing.assert_close(head_dots(h, w, b, vectors), dots, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(head_inverse_norm(h, w, b), 1 / y.norm(dim=1), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(head_maps(h, w, b), F.normalize(y, dim=1, eps=1e-6))


def test_free_bits_and_kl_weight_change_the_penalty_not_the_logged_kl():
    cos = torch.tensor([0.5, 0.3])
    kl_prior = torch.tensor([[1.0, 8.0], [3.0, 6.0]], requires_grad=True)  # (B, K) nats
    kl_pm = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    plain = hvae_loss(cos, kl_prior, kl_pm, cells=10).as_floats()
    assert plain["kl_prior"] == pytest.approx((9 + 9) / 2 / 10)
    assert plain["loss"] == pytest.approx(0.4 + 0.9 + 0.1)
    # Block 0's batch-mean KL (2 nats) is under 4 free nats: penalised as 4, no gradient.
    guarded = hvae_loss(cos, kl_prior, kl_pm, cells=10, kl_weight=0.5, free_bits=4.0)
    assert float(guarded.kl_prior.detach()) == plain["kl_prior"]
    assert float(guarded.elbo.detach()) == plain["elbo"]
    assert float(guarded.loss.detach()) == pytest.approx(0.4 + 0.5 * ((4 + 7) / 10 + 0.1))
    guarded.loss.backward()
    assert kl_prior.grad[:, 0].abs().max() == 0 and kl_prior.grad[:, 1].abs().min() > 0


def test_gaussian_kl_is_non_negative_zero_when_equal_and_analytic():
    g = torch.Generator().manual_seed(0)
    mu1, mu2, s1, s2 = (torch.randn(1000, generator=g) for _ in range(4))
    kl = gaussian_kl(mu1, s1, mu2, s2)
    assert (kl >= 0).all()
    assert torch.allclose(gaussian_kl(mu1, s1, mu1, s1), torch.zeros(1000), atol=1e-6)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu1, s1.exp()), torch.distributions.Normal(mu2, s2.exp())
    )
    torch.testing.assert_close(kl, ref, rtol=1e-4, atol=1e-5)


def test_model_kl_terms_non_negative_and_zero_for_equal_heads():
    torch.manual_seed(0)
    ds, present, future = _batch()
    model = HVAE(TINY, ds.embedding_table)
    out = model(present, future)
    assert (out.kl_prior >= 0).all() and (out.kl_pm >= 0).all()
    assert out.kl_pm.sum() > 0
    # Posterior-matching heads and encoder equal to the oracle ones, on the same input:
    # q_pm = q, so KL(q || q_pm) = 0 exactly.
    model.encoder_pm.load_state_dict(model.encoder.state_dict())
    for block in model.decoder.blocks:
        block.posterior_pm.load_state_dict(block.posterior.state_dict())
    out = model(future, future)
    assert torch.allclose(out.kl_pm, torch.zeros(2), atol=1e-6)


def test_both_encoders_receive_gradient():
    torch.manual_seed(0)
    ds, present, future = _batch()
    model = HVAE(TINY, ds.embedding_table)
    model.loss(present, future).loss.backward()
    for part in (model.encoder, model.encoder_pm, model.decoder):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads)
        assert sum(float(g.abs().sum()) for g in grads) > 0
    # The posterior-matching KL alone reaches both encoders.
    model.zero_grad()
    model(present, future).kl_pm.sum().backward()
    for part in (model.encoder, model.encoder_pm):
        assert sum(float(p.grad.abs().sum()) for p in part.parameters() if p.grad is not None)


# ---- the counts path --------------------------------------------------------------------------


def test_first_conv_on_counts_equals_dense():
    torch.manual_seed(0)
    table = torch.from_numpy(model_table())
    p, _ = model_scene_counts(2, 16, seed=3)
    counts = torch.from_numpy(model_scaled(p, table.numpy()))
    dense = torch.einsum("bchw,cd->bdhw", counts, table)
    conv = FirstConv(384, 24)
    torch.testing.assert_close(conv(counts, table), conv(dense), atol=1e-5, rtol=1e-5)


def test_counts_model_equals_dense_model():
    """A model on scaled counts and the same weights on dense maps: the same activations,
    loss and samples (same seed)."""
    torch.manual_seed(0)
    ds, present, future = _batch(mode="counts")
    table = ds.embedding_table
    counts_model = HVAE(TINY, table)
    dense_model = HVAE(TINY)
    missing = dense_model.load_state_dict(counts_model.state_dict(), strict=False)
    assert missing.unexpected_keys == ["embedding_table"] and not missing.missing_keys
    dp = torch.einsum("bchw,cd->bdhw", present, table)
    df = torch.einsum("bchw,cd->bdhw", future, table)
    torch.manual_seed(1)
    a = counts_model.loss(present, future)
    torch.manual_seed(1)
    b = dense_model.loss(dp, df)
    for key in ("loss", "cos_distance", "kl_prior", "kl_pm"):
        torch.testing.assert_close(getattr(a, key), getattr(b, key), atol=1e-5, rtol=1e-4)
    torch.manual_seed(2)
    with torch.no_grad():
        sa = counts_model.sample(present, 2)
    torch.manual_seed(2)
    with torch.no_grad():
        sb = dense_model.sample(dp, 2)
    torch.testing.assert_close(sa, sb, atol=1e-4, rtol=1e-4)


# ---- learning ---------------------------------------------------------------------------------


def test_tiny_overfits_four_maps():
    """80 steps on four maps: the cosine distance of samples and reconstructions falls well
    below that of the untrained model."""
    from bevbuild.model.predictor import load_predictor
    from bevbuild.model.trainer import TrainOptions, fit

    ds = model_pairs(4, 16, seed=11)
    present = torch.stack([ds[i][0] for i in range(4)])
    future = torch.stack([ds[i][1] for i in range(4)])
    table = ds.embedding_table

    def distances(model):
        with torch.no_grad():
            draws = model.sample(present, 2)
            rec = model.reconstruct(future)
        return (
            float(masked_cosine_distance(draws[:, 0], future, table).mean()),
            float(masked_cosine_distance(rec, future, table).mean()),
        )

    torch.manual_seed(0)
    before = distances(HVAE(TINY, table).eval())
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        fit(tmp, TINY, ds, TrainOptions(steps=80, progress=False, seed=0, checkpoint_every=1000))
        after = distances(load_predictor(tmp, device="cpu").model)
    assert before[0] > 0.5 and before[1] > 0.5
    assert after[0] < 0.25 * before[0]
    assert after[1] < 0.25 * before[1]


# ---- class balance (`class_balance`) -----------------------------------------------------------


def test_class_frequencies_and_weights_by_hand():
    from bevbuild.model.loss import balanced_class_weights, cell_class_weights, class_frequencies

    counts = torch.zeros(1, 3, 2, 2)
    counts[0, 0, 0, 0] = 3  # a cell of class 0
    counts[0, 1, 0, 1] = 1  # a cell of class 1
    counts[0, 0, 1, 0] = counts[0, 2, 1, 0] = 1  # half class 0, half class 2; (1, 1) unobserved
    freq = class_frequencies(counts)
    torch.testing.assert_close(freq, torch.tensor([1.5, 1.0, 0.5]) / 3)
    w = balanced_class_weights(freq, 1.0)  # ∝ 1/freq, mean cell weight 1
    torch.testing.assert_close(w, torch.tensor([2 / 3, 1.0, 2.0]))
    torch.testing.assert_close(
        cell_class_weights(counts * 7.0, w), torch.tensor([[[2 / 3, 1.0], [4 / 3, 0.0]]])
    )
    capped = balanced_class_weights(torch.tensor([0.98, 0.02 - 1e-6, 1e-6]), 1.0, max_ratio=10)
    assert capped.max() / capped.min() == pytest.approx(10.0)


def test_class_balanced_loss_is_the_weighted_mean_of_the_cosine_distance():
    cfg = TINY.replace(class_balance=0.5)
    torch.manual_seed(0)
    ds, present, future = _batch()
    model = HVAE(cfg, ds.embedding_table)
    weights = torch.rand(ds.num_classes) + 0.1
    model.class_weights.copy_(weights)
    torch.manual_seed(5)
    terms = model.loss(present, future)
    torch.manual_seed(5)
    out = model(present, future)
    pred = model.project(out.features)  # (B, D, H, W) unit
    # Independently: dense target cells, cosine, and each cell's weight from its raw shares.
    table = ds.embedding_table
    dense = torch.einsum("bchw,cd->bdhw", future, table)
    cos = (pred * F.normalize(dense, dim=1)).sum(1)
    share = future / future.sum(1, keepdim=True).clamp_min(1e-12)
    cell_w = torch.einsum("bchw,c->bhw", share, weights)
    seen = future.sum(1) > 0
    want = torch.stack(
        [((1 - cos[b]) * cell_w[b])[seen[b]].sum() / cell_w[b][seen[b]].sum() for b in range(2)]
    )
    torch.testing.assert_close(terms.cos_distance, want.mean(), atol=1e-5, rtol=1e-5)
    # Equal weights give the paper's unweighted mean.
    model.class_weights.fill_(1.0)
    torch.manual_seed(5)
    plain = HVAE(TINY, ds.embedding_table)
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if k != "class_weights"})
    torch.manual_seed(5)
    a = model.loss(present, future).cos_distance
    torch.manual_seed(5)
    b = plain.loss(present, future).cos_distance
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_class_balance_needs_counts_maps():
    with pytest.raises(ValueError, match="counts dataset"):
        HVAE(TINY.replace(class_balance=0.5))


def test_sampling_loads_no_training_code():
    """The predictor (and what `bevbuild benchmark` imports of the model) needs the device
    helpers, not the training loop or torchrun's set-up."""
    import subprocess
    import sys

    code = (
        "import sys; import bevbuild.model.predictor, bevbuild.model.head; "
        "print(sorted(m for m in sys.modules if m.startswith('bevbuild.model.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = out.stdout.strip()
    assert "bevbuild.model.device" in loaded
    for training in ("trainer", "ddp", "train"):
        assert f"'bevbuild.model.{training}'" not in loaded
