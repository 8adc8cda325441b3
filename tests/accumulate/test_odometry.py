"""Odometry and trajectory errors: the metrics against KISS-ICP's own (C++) implementation and
known answers; KISS-ICP and Open3D ICP on ray-cast scenes against ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.accumulate import acc_kiss_odometry, acc_make_log

from bevbuild.accumulate.ground_removal import non_ground
from bevbuild.accumulate.odometry import (
    absolute_trajectory_error,
    estimate_poses,
    kitti_relative_errors,
    relative_to_first,
    trajectory_errors,
)
from bevbuild.logs import LogReader


def _rot(yaw, pitch=0.0):
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return rz @ ry


def _trajectory(n, rng, step=1.2):
    poses = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.cumsum(rng.normal(0, 0.02, n))
    pos = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw), rng.normal(0, 0.01, n)], 1) * step, 0)
    for k in range(n):
        poses[k, :3, :3] = _rot(yaw[k], rng.normal(0, 0.005))
        poses[k, :3, 3] = pos[k]
    return poses


def _drifted(gt, rng, sigma_t=0.02, sigma_r=0.002):
    """gt with noise accumulated on its relative motions."""
    est = [gt[0].copy()]
    for k in range(1, len(gt)):
        delta = np.linalg.inv(gt[k - 1]) @ gt[k]
        noise = np.eye(4)
        noise[:3, :3] = _rot(rng.normal(0, sigma_r), rng.normal(0, sigma_r))
        noise[:3, 3] = rng.normal(0, sigma_t, 3)
        est.append(est[-1] @ delta @ noise)
    return np.stack(est)


@pytest.mark.parametrize("seed, n", [(0, 300), (1, 700), (2, 120)])
def test_errors_match_kiss_icp_metrics(seed, n):
    from kiss_icp.metrics import absolute_trajectory_error as kiss_ate
    from kiss_icp.metrics import sequence_error

    rng = np.random.default_rng(seed)
    gt = relative_to_first(_trajectory(n, rng))
    est = relative_to_first(_drifted(gt, rng))
    t_pct, r_deg = kitti_relative_errors(gt, est)
    kiss_t, kiss_r = sequence_error(gt, est)  # percent, degrees per metre
    assert t_pct == pytest.approx(kiss_t, rel=1e-5)
    # KISS-ICP takes acos of a float32 trace, imprecise for small angles: close, not equal
    assert r_deg == pytest.approx(kiss_r * 100, rel=1e-2)
    # ATE: against scipy's Kabsch solution (exact) and KISS-ICP's float32 one (close)
    from scipy.spatial.transform import Rotation

    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    rot, _ = Rotation.align_vectors(p_gt - p_gt.mean(0), p_est - p_est.mean(0))
    aligned = rot.apply(p_est - p_est.mean(0)) + p_gt.mean(0)
    want = np.sqrt(np.mean(np.sum((aligned - p_gt) ** 2, axis=1)))
    ate = absolute_trajectory_error(gt, est)
    assert ate == pytest.approx(want, rel=1e-9)
    assert ate == pytest.approx(kiss_ate(gt, est)[1], rel=2e-3)


def test_known_answers():
    rng = np.random.default_rng(3)
    gt = relative_to_first(_trajectory(400, rng))
    assert trajectory_errors(gt, gt) == pytest.approx(
        {"ate_rmse_m": 0.0, "rel_translation_pct": 0.0, "rel_rotation_deg_per_100m": 0.0}, abs=1e-6
    )
    # A rigid transform of the whole estimate leaves the aligned ATE at zero.
    moved = np.eye(4)
    moved[:3, :3], moved[:3, 3] = _rot(0.7), [5.0, -3.0, 1.0]
    assert absolute_trajectory_error(gt, moved @ gt) == pytest.approx(0.0, abs=1e-6)
    # Straight motion with every step 1 % too long: 1 % translation error, no rotation error.
    line = np.tile(np.eye(4), (300, 1, 1))
    line[:, 0, 3] = np.arange(300) * 1.5
    long = line.copy()
    long[:, 0, 3] *= 1.01
    t_pct, r_deg = kitti_relative_errors(line, long)
    # (segments end at the first frame past their length: up to one 1.5 m step longer)
    assert t_pct == pytest.approx(1.0, rel=1e-2) and r_deg == pytest.approx(0.0, abs=1e-9)
    # A constant yaw-rate error of 0.1 degree per 1.5 m step: 6.67 degrees per 100 m.
    turned = line.copy()
    for k in range(300):
        turned[k, :3, :3] = _rot(np.radians(0.1) * k)
    assert kitti_relative_errors(line, turned)[1] == pytest.approx(100 / 1.5 * 0.1, rel=2e-2)
    short = line[:20]  # 28.5 m: segments of 10..80 m
    assert kitti_relative_errors(short, short)[0] == pytest.approx(0.0)
    assert np.isnan(kitti_relative_errors(line[:5], line[:5])[0])


def test_non_ground_drops_the_ground_plane():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (500, 2)), rng.normal(-1.8, 0.02, 500)]
    wall = np.c_[rng.uniform(-30, 30, (200, 2)), rng.uniform(-1.2, 4.0, 200)]
    keep = non_ground(np.concatenate([ground, wall]), mount_height=1.8)
    assert not keep[:500].any() and keep[500:].all()


@pytest.fixture(scope="module")
def scene_log(tmp_path_factory):
    """A 120 m ray-cast street (32 x 512 sensor, 1 cm range noise) with ground truth."""
    path = tmp_path_factory.mktemp("odo") / "street"
    acc_make_log(
        path, frames=120, step_m=1.0, channels=32, azimuth=512, max_range=60, noise=0.01, seed=3
    )
    return LogReader(path)


def _semantic_select():
    from bevbuild.accumulate.ground_removal import registration_mask
    from bevbuild.taxonomy import Taxonomy

    tax = Taxonomy.load("carla")
    return registration_mask(tax, tax.index_of(np.arange(int(tax.ids.max()) + 2)))


def test_registration_mask_drops_ground_classes_then_keeps_a_ground_subsample():
    from bevbuild.accumulate.ground_removal import GROUND_AFTER_SWEEPS
    from bevbuild.logs import Frame

    select = _semantic_select()
    labels = np.array([1, 2, 10, 24, 25, 3, 6, 14, 9, 999, 1, 10], np.uint16)
    xyz = np.zeros((12, 3), np.float32)  # the first ten in one 2 m cube at the sensor,
    xyz[:5, 2] = [0.0, 0.05, 0.04, 0.1, 0.02]  # on ground that is not an exact plane
    xyz[-2:] = [[20.2, 0.3, -1.8], [20.9, 1.1, -1.7]]  # road and terrain in another cube
    frame = Frame(0, 0.0, None, xyz, np.zeros(12), np.zeros(12), labels)
    others = [True] * 5
    for _ in range(GROUND_AFTER_SWEEPS):  # until the map holds ground: none of it
        assert select(frame).tolist() == [False] * 5 + others + [False, False]
    for _ in range(3):  # then the first ground point of each cube, the same on every sweep
        assert select(frame).tolist() == [True] + [False] * 4 + others + [True, False]


def test_registration_mask_keeps_no_ground_of_an_exact_plane():
    """A noise-free plane (synthetic ground) offers only its rings, which move with the
    sensor: none of it is registered, however many sweeps."""
    from bevbuild.accumulate.ground_removal import GROUND_AFTER_SWEEPS, plane_rms
    from bevbuild.logs import Frame

    select = _semantic_select()
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (200, 2))
    plane = np.c_[xy, 0.01 * xy[:, 0] - 1.8].astype(np.float32)  # a gentle slope, exact
    labels = np.r_[np.full(190, 1), np.full(10, 3)].astype(np.uint16)  # road, building
    frame = Frame(0, 0.0, None, plane, np.zeros(200), np.zeros(200), labels)
    assert plane_rms(plane[:190]) < 1e-4
    for _ in range(GROUND_AFTER_SWEEPS + 3):
        assert select(frame).tolist() == [False] * 190 + [True] * 10
    noisy = plane.copy()
    noisy[:, 2] += rng.normal(0, 0.02, 200).astype(np.float32)  # 2 cm of range noise
    kept = select(Frame(0, 0.0, None, noisy, np.zeros(200), np.zeros(200), labels))
    assert 0 < kept[:190].sum() < 190 and kept[190:].all()


@pytest.mark.parametrize("extent_m", [60.0, 3000.0])  # cubes numbered densely, and not
def test_ground_subsample_is_the_first_point_of_each_cube(extent_m):
    from bevbuild.accumulate.ground_removal import ground_subsample

    rng = np.random.default_rng(1)
    xyz = rng.uniform(-extent_m, extent_m, (20000, 3)).astype(np.float32)
    xyz[:, 2] = rng.normal(-1.8, 0.5, len(xyz))
    xyz[5000:8000] = xyz[:3000]  # repeated points: the first of them counts
    cubes = np.floor(xyz.astype(np.float64) / 2.0).astype(np.int64)
    expected = np.sort(np.unique(cubes, axis=0, return_index=True)[1])
    np.testing.assert_array_equal(ground_subsample(xyz, 2.0), expected)
    assert ground_subsample(xyz[:0]).size == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_plane_rms_against_a_least_squares_solve(seed):
    from bevbuild.accumulate.ground_removal import plane_rms

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40, 40, (5000, 2))
    z = 0.02 * xy[:, 0] - 0.01 * xy[:, 1] - 1.8 + rng.normal(0, 0.01 * (seed + 1), len(xy))
    xyz = np.c_[xy, z].astype(np.float32)
    design = np.c_[xyz[:, :2].astype(np.float64), np.ones(len(xyz))]
    coef = np.linalg.lstsq(design, xyz[:, 2].astype(np.float64), rcond=None)[0]
    rms = np.sqrt(np.mean((xyz[:, 2] - design @ coef) ** 2))
    assert plane_rms(xyz) == pytest.approx(rms, rel=1e-9)
    line = np.c_[xy[:, 0], 2 * xy[:, 0], z].astype(np.float32)  # collinear x, y: singular
    design = np.c_[line[:, :2].astype(np.float64), np.ones(len(line))]
    coef = np.linalg.lstsq(design, line[:, 2].astype(np.float64), rcond=None)[0]
    rms = np.sqrt(np.mean((line[:, 2] - design @ coef) ** 2))
    assert plane_rms(line) == pytest.approx(rms, rel=1e-6)


@pytest.mark.parametrize("method, bound_pct", [("kiss-icp", 1.5), ("open3d", 6.0)])
def test_odometry_tracks_a_ray_cast_street(scene_log, method, bound_pct):
    gt = relative_to_first(scene_log.poses)
    est = estimate_poses(scene_log, method, 60.0, 1.8, select=_semantic_select())
    assert est.shape == gt.shape
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-9)
    errors = trajectory_errors(gt, est)
    assert errors["rel_translation_pct"] < bound_pct, errors
    assert errors["ate_rmse_m"] < 0.5, errors
    # the error grows with drift, not with the mere length of the path
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) < bound_pct / 100 * path * 2


def test_kiss_icp_deskews_raw_sweeps(tmp_path):
    # 1.5 m per sweep, points in the sensor frame of their own firing time
    acc_make_log(tmp_path / "raw", frames=70, step_m=1.5, channels=32, seed=3, raw=True)
    reader = LogReader(tmp_path / "raw")
    gt = relative_to_first(reader.poses)
    plain = trajectory_errors(gt, estimate_poses(reader, "kiss-icp", 60.0, 1.8))
    deskewed = trajectory_errors(
        gt, estimate_poses(reader, "kiss-icp", 60.0, 1.8, deskew_period=0.1)
    )
    assert deskewed["rel_translation_pct"] < 0.75 * plain["rel_translation_pct"], (plain, deskewed)
    assert deskewed["rel_translation_pct"] < 2.0


def test_kiss_icp_on_a_generated_town(town_log):
    """The issue's acceptance: KISS-ICP (the stage's own odometry task) on a generated town
    sequence (tests/_fixtures_world.py) stays below 1 % relative translation error."""
    result = acc_kiss_odometry(town_log, "town")
    assert result["has_gt"] and result["errors"]["rel_translation_pct"] < 1.0, result["errors"]


def test_kiss_icp_gives_the_same_poses_to_the_last_bit_on_every_run(scene_log):
    """#18 item 12: one registration thread by default, so a seed gives one dataset."""
    runs = [estimate_poses(scene_log, "kiss-icp", 60.0, 1.8, select=_semantic_select())]
    runs.append(estimate_poses(scene_log, "kiss-icp", 60.0, 1.8, select=_semantic_select()))
    assert runs[0].tobytes() == runs[1].tobytes()


def test_kiss_icp_without_point_times_gives_the_same_poses(scene_log):
    """Phase 1 reads no point times where it does not deskew (`SweepReader(times=False)`):
    the same points and labels, `t` None, and KISS-ICP's poses the same to the last bit."""
    from bevbuild.accumulate.inputs import SweepReader

    full, bare = SweepReader(scene_log.path), SweepReader(scene_log.path, times=False)
    for i in (0, len(full) - 1):
        a, b = full[i], bare[i]
        assert b.t is None and a.t is not None
        assert a.xyz.tobytes() == b.xyz.tobytes() and a.label.tobytes() == b.label.tobytes()
    with_times = estimate_poses(full, "kiss-icp", 60.0, 1.8, select=_semantic_select())
    without = estimate_poses(bare, "kiss-icp", 60.0, 1.8, select=_semantic_select())
    assert with_times.tobytes() == without.tobytes()
    with pytest.raises(ValueError, match="times"):
        estimate_poses(bare, "kiss-icp", 60.0, 1.8, deskew_period=0.1)


@pytest.mark.parametrize("raw", [False, True])
def test_kiss_odometry_registers_as_kiss_icp_register_frame(tmp_path, raw, monkeypatch):
    """`KissOdometry` (its conversions, the times it passes or leaves out) registers as the
    library's own call: the same poses to the last bit, on sweeps as they are and deskewed by
    point time, and the same state after."""
    from kiss_icp.kiss_icp import KissICP

    from bevbuild.accumulate.odometry import KissOdometry, kiss_icp_config

    monkeypatch.setattr(KissOdometry, "SEARCH_FIRST_MOTION", False)  # (the library has none)
    acc_make_log(tmp_path / "log", frames=25, step_m=1.5, channels=32, seed=3, raw=raw)
    reader = LogReader(tmp_path / "log")
    ours, theirs = KissOdometry(60.0, deskew=raw), KissICP(kiss_icp_config(60.0, deskew=raw))
    for i in range(len(reader)):
        frame = reader[i]
        keep = non_ground(frame.xyz, 1.8)
        xyz, t = frame.xyz[keep], frame.t[keep]
        ours.register(xyz, t if raw else None)
        theirs.register_frame(xyz.astype(np.float64), t.astype(np.float64))
        assert ours.icp.last_pose.tobytes() == theirs.last_pose.tobytes(), i
        assert ours.icp.last_delta.tobytes() == theirs.last_delta.tobytes(), i
    assert ours.icp.adaptive_threshold.get_threshold() == theirs.adaptive_threshold.get_threshold()
    assert ours.icp.local_map.point_cloud().tobytes() == theirs.local_map.point_cloud().tobytes()


def _accumulate_kiss(root, acc_workspace, **accumulate_section):
    import shutil

    from fixtures.accumulate import acc_recipe_dict

    from bevbuild.accumulate import accumulate
    from bevbuild.recipe import parse_recipe
    from bevbuild.workspace import Workspace

    src, _ = acc_workspace
    shutil.copytree(src / "logs", root / "logs")
    recipe = acc_recipe_dict(poses="kiss-icp", workers=2, **accumulate_section)
    recipe["accumulate"]["augment"] = {"copies": 0}
    accumulate(Workspace(root), parse_recipe(recipe, "test"), progress=False)
    return root / "bev"


def test_accumulate_with_kiss_icp_writes_the_same_bytes_twice(acc_workspace, tmp_path):
    import zarr

    stores = [_accumulate_kiss(tmp_path / k, acc_workspace) for k in ("a", "b")]
    for split in ("train", "eval"):
        a, b = (zarr.open_group(str(s / f"{split}.zarr"), mode="r") for s in stores)
        for name in ("pose", "present", "future"):
            assert a[name][:].tobytes() == b[name][:].tobytes(), (split, name)
        assert a.attrs["odometry_fallback"] == [] == b.attrs["odometry_fallback"]
        # the whole store: its metadata too (no timing in the attributes)
        for meta in sorted((stores[0] / f"{split}.zarr").rglob("zarr.json")):
            twin = stores[1] / meta.relative_to(stores[0])
            assert meta.read_bytes() == twin.read_bytes(), meta.relative_to(stores[0])


def test_ground_truth_fallback_is_recorded_and_said_loudly(acc_workspace, tmp_path, capfd):
    import zarr

    # a bound no estimate meets: every sequence falls back to its ground truth
    bev = _accumulate_kiss(
        tmp_path, acc_workspace, max_rel_translation_pct=1e-9, on_bad_odometry="gt"
    )
    err = capfd.readouterr().err
    assert "fell back to ground-truth poses for 3 sequence(s)" in err
    assert all(name in err for name in ("acc-a", "acc-b", "acc-c"))
    assert zarr.open_group(str(bev / "train.zarr"), mode="r").attrs["odometry_fallback"] == [
        "acc-a",
        "acc-b",
    ]
    assert zarr.open_group(str(bev / "eval.zarr"), mode="r").attrs["odometry_fallback"] == ["acc-c"]


def _kitti_layout_from(log: LogReader, root, frames: int):
    """A SemanticKITTI sequence folder without labels/ holding a log's first sweeps."""
    from fixtures.importing import KITTI_TR_00

    (root / "velodyne").mkdir(parents=True)
    for i in range(frames):
        xyz = log[i].xyz
        scan = np.hstack([xyz, np.zeros((len(xyz), 1), np.float32)]).astype("<f4")
        scan.tofile(root / "velodyne" / f"{i:06d}.bin")
    camera = KITTI_TR_00 @ log.poses[:frames] @ np.linalg.inv(KITTI_TR_00)
    np.savetxt(root / "poses.txt", camera[:, :3, :4].reshape(frames, 12), "%.12e")
    np.savetxt(root / "times.txt", 0.1 * np.arange(frames), "%.6e")
    p0 = " ".join(["0.0"] * 12)
    tr = " ".join(f"{v:.12e}" for v in KITTI_TR_00[:3, :4].reshape(-1))
    (root / "calib.txt").write_text(f"P0: {p0}\nP1: {p0}\nP2: {p0}\nP3: {p0}\nTr: {tr}\n")


def test_an_import_without_labels_registers_without_its_ground(town_log, tmp_path):
    """Labels that say nothing (every point `unlabeled`): Patchwork++ removes the ground,
    checked against the generator's labels, and KISS-ICP tracks the import."""
    import warnings

    from bevbuild.accumulate.ground_removal import PatchworkGround
    from bevbuild.accumulate.odometry import OdometryJob
    from bevbuild.accumulate.work import odometry_task
    from bevbuild.importers import import_logs
    from bevbuild.recipe import parse_recipe
    from bevbuild.taxonomy import Taxonomy
    from bevbuild.workspace import Workspace

    town = LogReader(town_log)
    ground_ids = [1, 2, 10, 24, 25]  # road, sidewalk, terrain, road marking, ground (CARLA)
    patchwork = PatchworkGround(1.8, 80.0)
    for i in (0, 100, 200):
        f = town[i]
        keep, truth = patchwork.mask(f.xyz), ~np.isin(f.label, ground_ids)
        assert (keep == truth).mean() > 0.85
        assert (keep & ~truth).sum() < 0.1 * (~truth).sum()  # little ground is left in
    frames = 150
    _kitti_layout_from(town, tmp_path / "src" / "00", frames)
    ws = Workspace(tmp_path / "ws")
    recipe = parse_recipe({"taxonomy": "semantickitti", "splits": {"val": ["00"]}}, "<test>")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no labels (test split?)"
        import_logs(ws, recipe, tmp_path / "src" / "00", "semantickitti", progress=False)
    imported = LogReader(ws.log("00"))
    assert len(imported) == frames and (imported[0].label == imported[0].label[0]).all()
    result = odometry_task(
        OdometryJob(
            name="00",
            log=str(ws.log("00")),
            method="kiss-icp",
            threads=1,
            num_classes=len(Taxonomy.load("semantickitti")),
            taxonomy="semantickitti",
            filter_dynamic=False,
            max_per_class=1000,
            seed=0,
        )
    )
    assert result["errors"]["rel_translation_pct"] < 1.5, result["errors"]
