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
