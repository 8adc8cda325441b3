"""The accumulate stage end to end on small ray-cast and analytic logs: geometry, filters,
counts against a direct per-point computation, augmentation, determinism, bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from fixtures.accumulate import (
    ACC_BUILDING,
    ACC_CAR,
    ACC_POLE,
    ACC_ROAD,
    acc_line_poses,
    acc_make_log,
    acc_points_log,
    acc_recipe_dict,
    acc_write_recipe,
)

from bevbuild.accumulate import accumulate
from bevbuild.accumulate.odometry import travelled
from bevbuild.accumulate.samples import TooShort, select_windows
from bevbuild.dataset import open_dataset, validate_dataset
from bevbuild.errors import BevbuildError
from bevbuild.model.data import BevDataset
from bevbuild.recipe import parse_recipe
from bevbuild.taxonomy import Taxonomy
from bevbuild.workspace import Workspace


def _run(root, recipe_dict, **kw):
    return accumulate(Workspace(root), parse_recipe(recipe_dict, "test"), progress=False, **kw)


@pytest.fixture(scope="module")
def acc_built(acc_workspace):
    """The fixture workspace accumulated once with gt poses (train: 2 augmented copies)."""
    root, recipe = acc_workspace
    return root, recipe, _run(root, recipe)


def _direct(reader, poses, frames, present_pose, grid, res, drop, tax, params=None, span=None):
    """Independent per-point computation: (H, W, C) counts of the frames' filtered points in the
    present's heading-up frame, optionally moved by the documented augmentation formula."""
    counts = np.zeros((grid, grid, len(tax)), np.int64)
    yaw = np.arctan2(present_pose[1, 0], present_pose[0, 0])
    for k in frames:
        f = reader[k]
        keep = (f.xyz[:, 2] + 1.8 <= 2.0) & ~np.isin(f.label, drop)
        world = f.xyz[keep].astype(np.float64) @ poses[k][:3, :3].T + poses[k][:3, 3]
        d = world[:, :2] - present_pose[:2, 3]
        x = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        y = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        if params is not None:
            rot, tx, ty, zoom, wx, wy = params.astype(np.float64)
            x, y = (
                zoom * (np.cos(rot) * x - np.sin(rot) * y + tx),
                zoom * (np.sin(rot) * x + np.cos(rot) * y + ty),
            )
            x = x + wx * np.clip(1 - (2 * x / span) ** 2, 0, None)
            y = y + wy * np.clip(1 - (2 * y / span) ** 2, 0, None)
        # cell i holds x in ((H/2 - i - 1) res, (H/2 - i) res]: count the far edges above x
        far_edges = (np.arange(1, grid + 1) - grid / 2) * res  # -(H/2 - k) res, ascending
        i = np.searchsorted(far_edges, -x, side="right")
        j = np.searchsorted(far_edges, -y, side="right")
        ok = (x <= grid / 2 * res) & (y <= grid / 2 * res) & (i < grid) & (j < grid)
        np.add.at(counts, (i[ok], j[ok], tax.index_of(f.label[keep][ok])), 1)
    return counts


def _dense(counts, table):
    emb = counts.astype(np.float64) @ table.astype(np.float64)
    norm = np.linalg.norm(emb, axis=-1, keepdims=True)
    return np.divide(emb, norm, out=np.zeros_like(emb), where=norm > 0)


# ---- geometry ------------------------------------------------------------------------------


def test_marker_lands_in_its_cell_heading_up_and_height_filter(tmp_path):
    poses = acc_line_poses(30, heading_deg=30.0)
    present = 8
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    rot = np.array([[c, -s], [s, c]])

    def at(ego_xy, height):  # world position of a point at ego (x, y) of the present frame
        xy = poses[present][:2, 3] + rot @ np.asarray(ego_xy)
        return [xy[0], xy[1], height]

    world = np.array([at((3.3, 1.7), 1.0), at((-2.5, -4.2), 1.9), at((1.2, 2.2), 2.5)])
    labels = np.array([ACC_POLE, ACC_ROAD, ACC_BUILDING], np.uint16)
    acc_points_log(tmp_path / "logs" / "line", poses, world, labels, "line")
    recipe = {
        "splits": {"eval": ["line"]},
        "accumulate": {
            "poses": "gt",
            "grid_size": 16,
            "resolution_m": 1.0,
            "past_horizon_m": 5.0,
            "future_horizon_m": 5.0,
            "spacing_m": 3.0,
        },
    }
    _run(tmp_path, recipe)
    store = open_dataset(tmp_path / "bev" / "eval.zarr")
    frames = np.asarray(store.group["frame"][...])
    assert frames.tolist()[:3] == [5, 8, 11]  # first present after 5 m, then every 3 m
    idx = frames.tolist().index(present)
    x, x_star = store.counts(idx)
    # ahead (+x) and left (+y) of the ego: upper-left quadrant, cell from the documented formula
    i, j = int(np.floor(8 - 3.3)), int(np.floor(8 - 1.7))
    assert (i, j) == (4, 6)
    assert np.argwhere(x[..., ACC_POLE]).tolist() == [[i, j]]
    assert x[i, j, ACC_POLE] == 6  # frames 3..8 each saw it once
    assert x_star[i, j, ACC_POLE] == 11  # frames 3..13
    # behind-right, 1.9 m above the ground: lower-right quadrant, kept
    assert np.argwhere(x[..., ACC_ROAD]).tolist() == [[10, 12]]
    # 2.5 m above the ground: filtered from both
    assert x[..., ACC_BUILDING].sum() == 0 and x_star[..., ACC_BUILDING].sum() == 0
    pose = np.asarray(store.group["pose"][idx])
    np.testing.assert_allclose(pose, poses[present])


def test_counts_embedding_equals_direct_mean_of_points(tmp_path):
    # Straight path along +x with poses on the fine grid: the fine map nests in the BEV cells,
    # so the accumulated cell embedding must equal the direct per-point mean exactly.
    acc_make_log(tmp_path / "logs" / "st", sequence="st", frames=30, kind="straight", seed=4)
    recipe = acc_recipe_dict(grid_size=32, resolution_m=1.0)
    recipe["splits"] = {"eval": ["st"]}
    _run(tmp_path, recipe)
    path = tmp_path / "bev" / "eval.zarr"
    store = open_dataset(path)
    tax = Taxonomy.load("carla")
    dropped = store.attrs["filters"]["dynamic"]["st"]["dropped_classes"]
    assert "car" in dropped
    drop = [tax.by_name(n).id for n in dropped]
    from bevbuild.logs import LogReader

    reader = LogReader(tmp_path / "logs" / "st")
    poses = reader.poses
    ds = BevDataset(path, mode="dense")
    frames = np.asarray(store.group["frame"][...])
    for idx in range(len(store)):
        p = int(frames[idx])
        start, end = p - 8, p + 12  # 1 m per frame: the horizons are 8 and 12 frames
        x_direct = _direct(reader, poses, range(start, p + 1), poses[p], 32, 1.0, drop, tax)
        xs_direct = _direct(reader, poses, range(start, end + 1), poses[p], 32, 1.0, drop, tax)
        x, x_star = store.counts(idx)
        np.testing.assert_array_equal(x, x_direct)
        np.testing.assert_array_equal(x_star, xs_direct)
        dense_x, dense_xs = (t.numpy().transpose(1, 2, 0) for t in ds[idx])
        np.testing.assert_allclose(dense_x, _dense(x_direct, tax.embedding_table), atol=1e-5)
        np.testing.assert_allclose(dense_xs, _dense(xs_direct, tax.embedding_table), atol=1e-5)


def test_curved_path_agrees_with_direct_binning(acc_built):
    # Rotated poses: fine cells straddle BEV cells, so agreement is close, not exact.
    root, _, _ = acc_built
    store = open_dataset(root / "bev" / "eval.zarr")
    tax = Taxonomy.load("carla")
    from bevbuild.logs import LogReader

    reader = LogReader(root / "logs" / "acc-c")
    dist = travelled(reader.poses)
    drop = [
        tax.by_name(n).id for n in store.attrs["filters"]["dynamic"]["acc-c"]["dropped_classes"]
    ]
    for idx in range(len(store)):
        p = int(store.group["frame"][idx])
        start = int(np.flatnonzero(dist <= dist[p] - 8.0 + 1e-9)[-1])
        direct = _direct(
            reader, reader.poses, range(start, p + 1), reader.poses[p], 32, 1.0, drop, tax
        )
        x, _ = store.counts(idx)
        seen_a, seen_b = x.any(-1), direct.any(-1)
        iou = (seen_a & seen_b).sum() / (seen_a | seen_b).sum()
        assert iou > 0.93
        both = seen_a & seen_b
        agree = (x.argmax(-1) == direct.argmax(-1))[both].mean()
        assert agree > 0.9
        assert abs(int(x.sum()) - int(direct.sum())) / direct.sum() < 0.02


# ---- x, x*, augmentation -------------------------------------------------------------------


def test_present_observed_within_future_and_split_layout(acc_built):
    root, recipe, result = acc_built
    train = open_dataset(root / "bev" / "train.zarr")
    evals = open_dataset(root / "bev" / "eval.zarr")
    assert validate_dataset(train.path) == [] and validate_dataset(evals.path) == []
    copy = np.asarray(train.group["copy"][...])
    aug = np.asarray(train.group["augmentation"][...])
    assert len(train) % 3 == 0 and copy.tolist()[:3] == [0, 1, 2]
    assert np.all(aug[copy == 0] == [0, 0, 0, 1, 0, 0])
    assert np.all(aug[copy > 0, 3] != 1)  # augmented copies carry their parameters
    assert np.all(np.asarray(evals.group["copy"][...]) == 0)
    assert np.all(np.asarray(evals.group["augmentation"][...]) == [0, 0, 0, 1, 0, 0])
    for store in (train, evals):
        for i in range(len(store)):
            x, x_star = store.counts(i)
            assert not np.any(x.any(-1) & ~x_star.any(-1))
            assert np.all(x_star >= x)
    assert result["splits"]["train"]["samples"] == len(train)
    assert train.attrs["sequences"] == ["acc-a", "acc-b"]
    assert train.attrs["format"] == "bevbuild-bev/1" and train.attrs["split"] == "train"


def test_augmented_copy_is_the_documented_transform_of_both_maps(acc_built):
    root, _, _ = acc_built
    store = open_dataset(root / "bev" / "train.zarr")
    tax = Taxonomy.load("carla")
    from bevbuild.logs import LogReader

    i = 4  # sequence acc-a, second present, copy 1
    info = store.sample_info(i)
    assert info["copy"] == 1 and info["sequence"] == "acc-a"
    reader = LogReader(root / "logs" / "acc-a")
    dist = travelled(reader.poses)
    p = info["frame"]
    start = int(np.flatnonzero(dist <= dist[p] - 8.0 + 1e-9)[-1])
    end = int(np.flatnonzero(dist >= dist[p] + 12.0 - 1e-9)[0])
    drop = [
        tax.by_name(n).id for n in store.attrs["filters"]["dynamic"]["acc-a"]["dropped_classes"]
    ]
    x, x_star = store.counts(i)
    for got, last in ((x, p), (x_star, end)):
        direct = _direct(
            reader, reader.poses, range(start, last + 1), reader.poses[p], 32, 1.0, drop, tax,
            params=info["augmentation"], span=32.0,
        )  # fmt: skip
        seen_a, seen_b = got.any(-1), direct.any(-1)
        assert (seen_a & seen_b).sum() / (seen_a | seen_b).sum() > 0.9
    original, _ = store.counts(i - 1)
    assert not np.array_equal(original.any(-1), x.any(-1))


def test_same_seed_same_dataset_other_seed_other_augmentation(acc_built, tmp_path):
    root, recipe, _ = acc_built
    (tmp_path / "logs").symlink_to(root / "logs")
    _run(tmp_path, recipe)
    a, b = open_dataset(root / "bev" / "train.zarr"), open_dataset(tmp_path / "bev" / "train.zarr")
    for name in ("present", "future", "augmentation", "pose", "frame", "copy"):
        np.testing.assert_array_equal(a.group[name][...], b.group[name][...])
    other = dict(recipe, seed=recipe["seed"] + 1)
    _run(tmp_path, other, splits=["train"])
    c = open_dataset(tmp_path / "bev" / "train.zarr")
    assert not np.array_equal(a.group["augmentation"][...], c.group["augmentation"][...])
    assert c.attrs["recipe_hash"] != a.attrs["recipe_hash"]


# ---- filters, streaming --------------------------------------------------------------------


def test_dynamic_filter_threshold_recorded_and_applied(acc_built, tmp_path):
    root, recipe, _ = acc_built
    store = open_dataset(root / "bev" / "eval.zarr")
    tax = Taxonomy.load("carla")
    dyn = store.attrs["filters"]["dynamic"]["acc-c"]
    assert dyn["enabled"] and dyn["fit_on"] == "points"
    sims = tax.embedding_table @ tax.query_embedding("dynamic")
    dropped = {c.name for c, s in zip(tax.classes, sims, strict=True) if s > dyn["tau"]}
    assert dropped == set(dyn["dropped_classes"])
    assert "car" in dropped and "road" not in dropped
    total = sum(store.counts(i)[1][..., ACC_CAR].sum() for i in range(len(store)))
    assert total == 0
    (tmp_path / "logs").symlink_to(root / "logs")
    keep = dict(recipe, accumulate=dict(recipe["accumulate"], filter_dynamic=False))
    _run(tmp_path, keep, splits=["eval"])
    kept = open_dataset(tmp_path / "bev" / "eval.zarr")
    assert sum(kept.counts(i)[1][..., ACC_CAR].sum() for i in range(len(kept))) > 0


def test_memory_is_bounded_by_the_window(tmp_path):
    for name, frames in (("short", 40), ("long", 120)):
        acc_make_log(tmp_path / "logs" / name, sequence=name, frames=frames, seed=7, step_m=0.8)
    recipe = acc_recipe_dict()
    recipe["splits"] = {"eval": ["short", "long"]}
    result = _run(tmp_path, recipe)
    short, long = result["sequences"]["short"], result["sequences"]["long"]
    from bevbuild.logs import LogReader

    dist = travelled(LogReader(tmp_path / "logs" / "long").poses)
    store = open_dataset(tmp_path / "bev" / "eval.zarr")
    presents = np.asarray(store.group["frame"][...])[store.group["sequence_index"][...] == 1]
    window_frames = max(
        np.flatnonzero(dist >= dist[p] + 12 - 1e-9)[0]
        - np.flatnonzero(dist <= dist[p] - 8 + 1e-9)[-1]
        + 1
        for p in presents
    )
    assert long["peak_cached_frames"] <= window_frames
    assert long["samples"] > 2.5 * short["samples"]
    assert long["peak_map_entries"] < 1.6 * short["peak_map_entries"]


def test_select_windows_spacing_and_horizons():
    dist = np.cumsum(np.r_[0, np.random.default_rng(0).uniform(0.2, 1.5, 200)])
    w = select_windows(dist, 10.0, 20.0, 4.0)
    assert dist[w.present[0] - 1] < 10.0 <= dist[w.present[0]]
    assert np.all(np.diff(dist[w.present]) >= 4.0 - 1e-9)
    assert np.all(dist[w.present] - dist[w.start] >= 10.0 - 1e-9)
    assert np.all(dist[w.present] - dist[w.start + 1] < 10.0)  # the last such frame
    assert np.all(dist[w.end] - dist[w.present] >= 20.0 - 1e-9)
    assert np.all(dist[w.end - 1] - dist[w.present] < 20.0)
    assert dist[-1] - dist[w.present[-1]] >= 20.0
    with pytest.raises(TooShort):
        select_windows(dist[:20], 10.0, 20.0, 4.0)


# ---- odometry inside the stage -------------------------------------------------------------


def test_kiss_icp_errors_reported_and_bad_odometry_policy(acc_workspace, tmp_path):
    root, recipe = acc_workspace
    (tmp_path / "logs").symlink_to(root / "logs")
    strict = dict(recipe, accumulate=dict(recipe["accumulate"], max_rel_translation_pct=1e-6))
    result = _run(tmp_path, strict, poses="kiss-icp", splits=["eval"])
    entry = result["odometry"]["acc-c"]
    assert entry["method"] == "kiss-icp" and entry["flagged"] and entry["used"] == "gt"
    for key in ("ate_rmse_m", "rel_translation_pct", "rel_rotation_deg_per_100m"):
        assert entry[key] is not None and entry[key] >= 0
    import json

    written = json.loads((tmp_path / "bev" / "odometry.json").read_text())
    assert written["acc-c"]["method"] == "kiss-icp"
    exclude = dict(strict, accumulate=dict(strict["accumulate"], on_bad_odometry="exclude"))
    result = _run(tmp_path, exclude, poses="kiss-icp", splits=["eval"])
    assert result["excluded"] == ["acc-c"] and result["splits"]["eval"]["samples"] == 0
    store = open_dataset(tmp_path / "bev" / "eval.zarr")
    assert len(store) == 0 and store.attrs["excluded"] == ["acc-c"]


# ---- bad input -----------------------------------------------------------------------------


def test_too_short_sequence_is_one_line_naming_it(tmp_path, capsys):
    acc_make_log(tmp_path / "logs" / "tiny", sequence="tiny", frames=10, step_m=1.0)
    recipe = acc_recipe_dict()
    recipe["splits"] = {"train": ["tiny"]}
    with pytest.raises(BevbuildError, match=r"'tiny' travels 9\.0 m, 11\.0 m short"):
        _run(tmp_path, recipe)
    from bevbuild.cli import main

    path = acc_write_recipe(tmp_path / "r.toml", recipe)
    rc = main(["-w", str(tmp_path), "-p", str(path), "accumulate"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "11.0 m short" in err[0] and "tiny" in err[0]
    assert not (tmp_path / "bev" / "train.zarr").exists()


def test_missing_logs_name_the_stage_to_run(tmp_path, capsys):
    from bevbuild.cli import main

    path = acc_write_recipe(tmp_path / "r.toml", acc_recipe_dict())
    rc = main(["-w", str(tmp_path / "ws"), "-p", str(path), "accumulate"])
    err = capsys.readouterr().err
    assert rc == 2 and "bevbuild generate-world" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "ws" / "logs").mkdir(parents=True)
    rc = main(["-w", str(tmp_path / "ws"), "-p", str(path), "accumulate", "--poses", "bogus"])
    assert rc == 2


def test_cli_accumulate_and_show(acc_workspace, tmp_path, capsys):
    from bevbuild.cli import main

    root, recipe = acc_workspace
    ws = tmp_path / "ws"
    (ws / "logs").parent.mkdir(parents=True)
    (ws / "logs").symlink_to(root / "logs")
    path = acc_write_recipe(tmp_path / "r.toml", recipe)
    rc = main(["accumulate", "-w", str(ws), "-p", str(path), "--splits", "eval"])
    out = capsys.readouterr().out
    assert rc == 0 and "odometry" in out and "acc-c" in out
    assert (ws / "bev" / "eval.zarr").is_dir() and not (ws / "bev" / "train.zarr").exists()
    assert (ws / "bev" / "odometry.json").is_file() and (ws / "bev" / "recipe.toml").is_file()
    png = tmp_path / "s.png"
    rc = main(
        [
            "-w",
            str(ws),
            "show",
            str(ws / "bev" / "eval.zarr"),
            "-i",
            "1",
            "-q",
            "road",
            "-o",
            str(png),
        ]
    )
    out = capsys.readouterr()
    assert rc == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc = main(["-w", str(ws), "show", str(ws / "bev" / "eval.zarr"), "-i", "99"])
    assert rc == 2 and "out of range" in capsys.readouterr().err
    shutil.rmtree(ws / "bev")


def test_raw_sweeps_are_deskewed_by_point_time(tmp_path):
    # The same drive twice: sweeps cast from their frame's pose, and raw sweeps fired while
    # moving (2 m per sweep). Deskewed, the raw log accumulates to nearly the same maps.
    kw = {"frames": 30, "step_m": 2.0, "seed": 5}
    acc_make_log(tmp_path / "logs" / "still", sequence="still", **kw)
    acc_make_log(tmp_path / "logs" / "raw", sequence="raw", raw=True, **kw)
    recipe = acc_recipe_dict(past_horizon_m=10.0, future_horizon_m=10.0, spacing_m=8.0)

    def maps(name, **acc):
        ws = tmp_path / f"ws-{name}-{len(acc)}"
        (ws / "logs").mkdir(parents=True)
        (ws / "logs" / name).symlink_to(tmp_path / "logs" / name)
        r = dict(recipe, splits={"eval": [name]}, accumulate=dict(recipe["accumulate"], **acc))
        _run(ws, r)
        store = open_dataset(ws / "bev" / "eval.zarr")
        return [store.counts(i)[1] for i in range(len(store))]

    def agreement(a, b):  # walls and poles (where skew shows): IoU of their cells
        a, b = (m[..., [ACC_BUILDING, ACC_POLE]].any(-1) for m in (a, b))
        return (a & b).sum() / (a | b).sum()

    still, deskewed, skewed = maps("still"), maps("raw"), maps("raw", deskew=False)
    assert len(still) == len(deskewed) >= 2
    good = [agreement(a, b) for a, b in zip(still, deskewed, strict=True)]
    bad = [agreement(a, b) for a, b in zip(still, skewed, strict=True)]
    assert min(good) > 0.85 and np.mean(bad) < np.mean(good) - 0.25, (good, bad)


def test_open_vocabulary_log_gives_the_dense_maps_of_its_closed_set_twin(tmp_path):
    # The same scene twice: labels, and float16 h* per point instead of labels. The dense
    # dataset of the second must match the counts dataset of the first, cell by cell.
    tax = Taxonomy.load("carla")
    kw = {"frames": 24, "step_m": 1.0, "seed": 6}
    acc_make_log(tmp_path / "logs" / "closed", sequence="closed", **kw)
    acc_make_log(
        tmp_path / "logs" / "open", sequence="open", embedding_table=tax.embedding_table, **kw
    )
    recipe = acc_recipe_dict(filter_dynamic=False, augment={"copies": 1})
    recipe["splits"] = {"train": ["closed"], "eval": ["open"]}
    with pytest.raises(BevbuildError, match="mix closed-set and open-vocabulary"):
        _run(tmp_path, recipe)
    for split, name in (("train", "closed"), ("eval", "open")):
        r = dict(recipe, splits={split: [name]})
        _run(tmp_path, r)
    counts = open_dataset(tmp_path / "bev" / "train.zarr")
    dense = open_dataset(tmp_path / "bev" / "eval.zarr")
    assert counts.attrs["mode"] == "counts" and dense.attrs["mode"] == "dense"
    assert "present_emb" in dense.group and "present" not in dense.group
    assert validate_dataset(dense.path) == []
    originals = np.flatnonzero(np.asarray(counts.group["copy"][...]) == 0)
    assert len(originals) == len(dense)
    a, b = BevDataset(counts.path), BevDataset(dense.path)
    for i, j in zip(originals, range(len(dense)), strict=True):
        for x, y in zip(a[int(i)], b[j], strict=True):
            np.testing.assert_array_equal(x.norm(dim=0) > 0, y.norm(dim=0) > 0)
            cos = (x * y).sum(0)[x.norm(dim=0) > 0]
            assert float(cos.min()) > 0.999
