"""The `present` and `nearest` baselines."""

from __future__ import annotations

import numpy as np
import torch

from bevbuild.baselines import nearest, present


def _map(seed=0, c=3, h=17, w=13, observed=0.2):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(c, h, w)).astype(np.float32)
    x[:, rng.random((h, w)) > observed] = 0.0
    return x


def test_nearest_copies_the_closest_observed_cell_and_keeps_observed_ones():
    x = _map()
    out = nearest(x)
    observed = np.any(x != 0, axis=0)
    np.testing.assert_array_equal(out[:, observed], x[:, observed])
    obs_ij = np.argwhere(observed)
    h, w = observed.shape
    for i in range(h):
        for j in range(w):
            if observed[i, j]:
                continue
            d = np.hypot(*(obs_ij - (i, j)).T)
            # The copied vector is one of the observed cells at the smallest distance.
            nearest_cells = obs_ij[np.isclose(d, d.min())]
            assert any(np.array_equal(out[:, i, j], x[:, a, b]) for a, b in nearest_cells)
    assert np.all(np.any(out != 0, axis=0))


def test_nearest_on_torch_matches_numpy_and_handles_empty_maps():
    x = _map(seed=3)
    np.testing.assert_array_equal(nearest(torch.from_numpy(x)).numpy(), nearest(x))
    empty = np.zeros((2, 4, 4), np.float32)
    assert not nearest(empty).any()


def test_present_is_x_itself():
    x = torch.from_numpy(_map(seed=1))
    assert torch.equal(present(x), x)


def test_baseline_predictors_draw_the_baseline_for_every_map_of_a_batch():
    from bevbuild.baselines import Nearest, Present

    x = torch.from_numpy(np.stack([_map(seed=s) for s in range(3)]))
    for predictor, fill in ((Present(), present), (Nearest(), nearest)):
        draws = predictor.sample(x, 4)
        assert draws.shape == (3, 4, *x.shape[1:]) and predictor.deterministic
        for b in range(3):
            for k in range(4):
                assert torch.equal(draws[b, k], fill(x[b]))


def test_jitter_keeps_x_and_shifts_nearests_fill_by_at_most_three_cells():
    from bevbuild.baselines import Jitter, embedding_basis

    table = torch.from_numpy(np.random.default_rng(4).normal(size=(5, 12))).float()
    counts = torch.from_numpy(np.random.default_rng(5).integers(0, 3, size=(2, 5, 17, 13)))
    counts[:, :, np.random.default_rng(6).random((17, 13)) > 0.3] = 0
    x = torch.nn.functional.normalize(torch.einsum("bchw,cd->bdhw", counts.float(), table), dim=1)
    draws = Jitter(seed=3).sample(x, 6)
    assert torch.equal(draws, Jitter(seed=3).sample(x, 6))  # seeded
    assert not torch.equal(draws, Jitter(seed=4).sample(x, 6))
    for b in range(2):
        observed = (x[b] != 0).any(dim=0)
        filled = torch.from_numpy(nearest(x[b].numpy()))
        for k in range(6):
            assert torch.equal(draws[b, k][:, observed], x[b][:, observed])
            # Some offset in {-3..3}² (edges replicated) gives the unobserved cells.
            fits = []
            for dy in range(-3, 4):
                for dx in range(-3, 4):
                    rows = (torch.arange(17) - dy).clamp(0, 16)
                    cols = (torch.arange(13) - dx).clamp(0, 12)
                    moved = filled[:, rows][:, :, cols]
                    fits.append(torch.equal(moved[:, ~observed], draws[b, k][:, ~observed]))
            assert any(fits)
    # In the embedding table's span: the same maps from the same seed, and for one map
    # (as the benchmark draws) the same whether its draws come in one call or in chunks.
    basis = embedding_basis(table)
    h, w, _ = Jitter(seed=3, basis=basis).sample_head(x, 6)
    maps = torch.einsum("dr,bnrhw->bndhw", w, h)
    assert (maps - draws).abs().max() < 1e-5  # float32 rounding of the basis
    one = Jitter(seed=3, basis=basis).sample_head
    chunked = torch.cat([one(x[:1], 4)[0], one(x[:1], 2)[0]], dim=1)
    assert torch.equal(chunked, Jitter(seed=3, basis=basis).sample_head(x[:1], 6)[0])
    assert Jitter().sample_head is None  # without a basis it is scored by its maps
