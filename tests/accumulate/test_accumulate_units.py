"""Units of the accumulate stage: the fine world map, the augmentation transform and its
sampling, the fused binning path and the counts binner, against direct computations."""

from __future__ import annotations

import numpy as np
import pytest

from bevbuild.accumulate import augment as aug
from bevbuild.accumulate.bev import FineMap, Grid, cell_index_xy, key_cells, key_labels
from bevbuild.accumulate.binning import CountsBinner, bin_sample_plain
from bevbuild.recipe import AugmentConfig


def _points(rng, n, spread=40.0):
    return rng.uniform(-spread, spread, (n, 2)), rng.integers(0, 29, n)


def test_fine_map_add_and_remove_are_exact_and_order_free():
    rng = np.random.default_rng(0)
    pts = [_points(rng, 3000) for _ in range(6)]
    frames = [FineMap.from_points(xy, 0.125, label=lab) for xy, lab in pts]
    forward = FineMap.empty(0.125).combined(frames[:4], [])
    forward = forward.combined(frames[4:], frames[:2])  # slide: +4, +5, -0, -1
    direct = FineMap.empty(0.125).combined(frames[2:], [])
    for name in ("keys", "count", "sx", "sy"):
        np.testing.assert_array_equal(getattr(forward, name), getattr(direct, name))
    empty = direct.combined([], frames[2:])
    assert len(empty) == 0


def test_fine_map_centroids_are_the_points_centroids():
    rng = np.random.default_rng(1)
    xy, lab = _points(rng, 20000, spread=5.0)
    m = FineMap.from_points(xy, 0.5, label=lab)
    # independent: group by (floor(-x / 0.5), floor(-y / 0.5), label)
    key = {}
    for p, c in zip(xy, lab, strict=True):
        k = (int(np.floor(-p[0] / 0.5)), int(np.floor(-p[1] / 0.5)), int(c))
        key.setdefault(k, []).append(p)
    assert len(key) == len(m) and m.count.sum() == len(xy)
    cx = m.centroids()
    labels = key_labels(m.keys)
    for i in rng.choice(len(m), 50, replace=False):
        x, y = cx[i]
        k = (int(np.floor(-x / 0.5)), int(np.floor(-y / 0.5)), int(labels[i]))
        want = np.mean(key[k], axis=0)
        np.testing.assert_allclose(cx[i], want, atol=1e-6)


def _grouped(xy, cell, lab):
    """Independent of FineMap: {(ix, iy, label): [points, sum of x offsets, of y offsets]},
    the offsets as the documented integers of 2^-20 cells, grouped in a dict."""
    out: dict = {}
    for (x, y), c in zip(xy, lab, strict=True):
        sx, sy = -x / cell, -y / cell
        ix, iy = int(np.floor(sx)), int(np.floor(sy))
        e = out.setdefault((ix, iy, int(c)), [0, 0, 0])
        e[0] += 1
        e[1] += min(max(int(np.floor((sx - ix) * 2**20)), 0), 2**20 - 1)
        e[2] += min(max(int(np.floor((sy - iy) * 2**20)), 0), 2**20 - 1)
    return out


@pytest.mark.parametrize("spread", [30.0, 1e5])  # a packed sort; keys too wide to pack
def test_fine_map_entries_are_exact_integer_sums_of_their_points(spread):
    rng = np.random.default_rng(7)
    xy, lab = _points(rng, 4000, spread=spread)
    xy[1000:2000] = xy[:1000] + rng.uniform(-0.01, 0.01, (1000, 2))  # shared cells
    lab[1000:2000] = lab[:1000]
    cell = 0.078
    want = _grouped(xy, cell, lab)
    m = FineMap.from_points(xy, cell, label=lab)
    ix, iy = key_cells(m.keys)
    got = {
        (int(a), int(b), int(c)): [int(n), int(x), int(y)]
        for a, b, c, n, x, y in zip(ix, iy, key_labels(m.keys), m.count, m.sx, m.sy, strict=True)
    }
    assert got == want
    assert np.all(np.diff(m.keys) > 0)
    # the window maps: parts added and removed equal the map of the points left
    parts = [FineMap.from_points(xy[k::4], cell, label=lab[k::4]) for k in range(4)]
    slid = FineMap.empty(cell).combined(parts[:3], []).combined(parts[3:], parts[:1])
    rest = np.concatenate([np.arange(len(xy))[k::4] for k in (1, 2, 3)])
    direct = FineMap.from_points(xy[rest], cell, label=lab[rest])
    for name in ("keys", "count", "sx", "sy"):
        np.testing.assert_array_equal(getattr(slid, name), getattr(direct, name))


def test_open_vocabulary_fine_map_sums_embeddings_in_point_order():
    rng = np.random.default_rng(8)
    xy, _ = _points(rng, 3000, spread=2.0)
    emb = rng.normal(size=(3000, 8)).astype(np.float16)
    m = FineMap.from_points(xy, 0.5, emb=emb)
    ix, iy = key_cells(m.keys)
    cells = np.floor(-xy / 0.5).astype(np.int64)
    for i in rng.choice(len(m), 20, replace=False):
        rows = np.flatnonzero((cells[:, 0] == ix[i]) & (cells[:, 1] == iy[i]))
        want = np.zeros(8, np.float32)
        for r in rows:  # float32, one point after the other
            want += emb[r].astype(np.float32)
        np.testing.assert_array_equal(m.emb[i], want)
        assert m.count[i] == len(rows)


def test_warp_fixes_the_edges_moves_the_centre_and_is_monotone():
    span = 64.0
    xy = np.stack([np.linspace(-32, 32, 2001), np.zeros(2001)], 1)
    params = np.array([0, 0, 0, 1, 0.15 * span, -0.15 * span], np.float32)
    out = aug.apply(xy, params, span)
    assert out[0, 0] == pytest.approx(-32) and out[-1, 0] == pytest.approx(32)
    assert out[1000, 0] == pytest.approx(0.15 * span) and out[1000, 1] == pytest.approx(
        -0.15 * span
    )
    assert np.all(np.diff(out[:, 0]) > 0)
    # outside the grid: unchanged
    far = aug.apply(np.array([[40.0, -50.0]]), params, span)
    np.testing.assert_allclose(far, [[40.0, -50.0]], atol=1e-9)


def test_rotation_translation_zoom_as_documented():
    xy = np.array([[1.0, 0.0], [0.0, 2.0]])
    params = np.array([np.pi / 2, 3.0, -1.0, 2.0, 0, 0], np.float32)
    out = aug.apply(xy, params, 1000.0)
    # zoom * (R(90°) p + t): (1, 0) -> 2 * ((0, 1) + (3, -1)) = (6, 0)
    np.testing.assert_allclose(out, [[6.0, 0.0], [2 * (-2 + 3), 2 * (0 - 1)]], atol=1e-5)


def test_sampled_parameters_respect_the_config():
    cfg = AugmentConfig(copies=4, max_translation_m=10.0, zoom_std=0.1)
    params = aug.sample_augmentations(np.random.default_rng(5), 5000, cfg, 80.0)
    assert params.dtype == np.float32 and params.shape == (5000, 6)
    assert np.all(np.abs(params[:, 0]) <= np.pi)
    assert np.all(np.hypot(params[:, 1], params[:, 2]) <= 10.0 + 1e-5)
    assert params[:, 3].min() >= 0.8 - 1e-6 and params[:, 3].max() <= 1.2 + 1e-6
    assert np.abs(params[:, 4:]).max() <= 0.15 * 80.0 + 1e-4
    assert 0.09 < params[:, 3].std() < 0.1
    again = aug.sample_augmentations(np.random.default_rng(5), 5000, cfg, 80.0)
    np.testing.assert_array_equal(params, again)
    plain = aug.sample_augmentations(
        np.random.default_rng(5), 10, AugmentConfig(rotation=False, warp=False, zoom_std=0), 80.0
    )
    assert np.all(plain[:, [0, 3, 4, 5]] == [0, 1, 0, 0])


@pytest.mark.parametrize("grid, res", [(128, 0.5), (256, 0.3125)])
def test_fused_augmented_cells_equal_the_reference_path(grid, res):
    rng = np.random.default_rng(grid)
    xy = rng.uniform(-0.8 * grid * res, 0.8 * grid * res, (50000, 2)).astype(np.float32)
    params = aug.sample_augmentations(rng, 8, AugmentConfig(), grid * res)
    for p in params:
        ref = cell_index_xy(*aug.apply_xy(xy[:, 0], xy[:, 1], p, grid * res), grid, res)
        got = aug.augmented_cells(xy[:, 0], xy[:, 1], p, grid * res, grid, res)
        np.testing.assert_array_equal(got, ref)
        assert (got < 0).any() and (got >= 0).any()


def _window_maps(rng, cell=0.078125, spread=60.0):
    """Two window maps of random weighted points around an ego off the origin."""
    maps = []
    for n in (30000, 20000):
        xy = rng.uniform(-spread, spread, (n, 2)) + [310.0, -45.0]
        maps.append(FineMap.from_points(xy, cell, label=rng.integers(0, 29, n)))
    return maps


def _binned_directly(m, pose, copy, grid, classes):
    """Independent: each entry's ego-frame centroid, its cell (the documented transform),
    np.bincount of the entries' point counts into cell x class."""
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    d = m.centroids() - pose[:2, 3]
    x = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    y = np.cos(yaw) * d[:, 1] - np.sin(yaw) * d[:, 0]
    if aug.is_identity(copy):
        cells = cell_index_xy(x, y, grid.size, grid.resolution)
    else:
        x, y = x.astype(np.float32), y.astype(np.float32)
        cells = aug.augmented_cells(x, y, copy, grid.span, grid.size, grid.resolution)
    inside = cells >= 0
    flat = cells[inside] * classes + key_labels(m.keys[inside])
    n = grid.size * grid.size * classes
    counts = np.bincount(flat, weights=m.count[inside], minlength=n)
    return counts.reshape(grid.size, grid.size, classes)


@pytest.mark.parametrize("size, res", [(128, 0.5), (256, 0.3125)])
def test_counts_binner_equals_a_direct_bincount_of_each_copy(size, res):
    rng = np.random.default_rng(size)
    grid = Grid(size, res, res / 4)
    a_map, b_map = _window_maps(rng, grid.fine)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]]
    pose[:2, 3] = [305.0, -40.0]
    params = np.vstack([aug.IDENTITY, aug.sample_augmentations(rng, 4, AugmentConfig(), 64.0)])
    binner = CountsBinner(grid, 29, len(params))
    for _ in range(2):  # buffers reused: the second sample is binned from clean counts
        presents, futures, saturated = binner(a_map, b_map, pose, params)
        assert saturated == 0
        for c, copy in enumerate(params):
            x = _binned_directly(a_map, pose, copy, grid, 29)
            np.testing.assert_array_equal(presents[c], x)
            x_star = x + _binned_directly(b_map, pose, copy, grid, 29)
            np.testing.assert_array_equal(futures[c], x_star)
    plain = bin_sample_plain(a_map, b_map, pose, params, grid, 29, dense=False)
    for got, want in zip((presents, futures, saturated), plain, strict=True):
        np.testing.assert_array_equal(got, want)


def test_counts_binner_saturates_as_the_plain_path():
    rng = np.random.default_rng(3)
    grid = Grid(64, 0.5, 0.125)
    a_map, b_map = _window_maps(rng, grid.fine, spread=10.0)
    pose = np.eye(4)
    pose[:2, 3] = [310.0, -45.0]
    heavy = FineMap.from_points(np.array([[310.1, -45.1]]), grid.fine, label=np.array([5]))
    heavy.count[:] = 70000  # one entry of more points than a uint16 count holds
    a_map = a_map.combined([heavy], [])
    params = np.vstack([aug.IDENTITY, aug.sample_augmentations(rng, 2, AugmentConfig(), 32.0)])
    got = CountsBinner(grid, 29, len(params))(a_map, b_map, pose, params)
    want = bin_sample_plain(a_map, b_map, pose, params, grid, 29, dense=False)
    assert want[2] >= 2 * len(params)  # x and x* of every copy
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
