"""import-logs --format nuscenes: the release's tables and files into one log per scene."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest
from fixtures.importing import (
    NUSCENES_LIDAR_TOP,
    make_nuscenes_layout,
    nuscenes_rigid_reference,
    write_nuscenes_layout,
)

from bevbuild.cli import main
from bevbuild.dataset import validate_dataset
from bevbuild.errors import BevbuildError
from bevbuild.importers import ImportLogsWarning, import_logs, import_tree
from bevbuild.logs import LogReader, LogWriter, validate_log
from bevbuild.recipe import load_recipe, parse_recipe
from bevbuild.taxonomy import Taxonomy
from bevbuild.workspace import Workspace


def _recipe(**import_section):
    return parse_recipe(
        {"taxonomy": "nuscenes", "import": import_section, "splits": {"val": ["scene-0001"]}},
        "<test>",
    )


def test_every_scene_becomes_a_log_of_its_labelled_key_frames(tmp_path):
    layout = make_nuscenes_layout(tmp_path / "nuscenes", scenes=2, frames=3, sweeps_between=2)
    ws = Workspace(tmp_path / "ws")
    result = import_tree(ws, _recipe(), layout["root"], "nuscenes", progress=False)

    assert [s["sequence"] for s in result["sequences"]] == ["scene-0001", "scene-0002"]
    for name, scene in layout["scenes"].items():
        assert validate_log(ws.log(name)) == []
        assert main(["validate", str(ws.log(name))]) == 0
        log = LogReader(ws.log(name))
        assert log.meta["source"] == "nuscenes" and log.meta["taxonomy"] == "nuscenes"
        assert log.meta["import"]["version"] == "v1.0-mini"
        assert log.meta["sensor"]["mount_height_m"] == pytest.approx(1.84023)
        assert log.frame_ids.tolist() == [0, 1, 2]  # key frames only: no sweep, no camera
        np.testing.assert_allclose(log.timestamps, scene["timestamps"], atol=1e-6)
        # The sensor frame has the ego's axes: the points come back as the scene's, and the
        # poses are the scene's with the first key frame's sensor at the origin.
        expected = scene["poses"].copy()
        expected[:, :3, 3] -= expected[0, :3, 3]
        np.testing.assert_allclose(log.poses, expected, atol=1e-9)
        for i, frame in enumerate(log):
            np.testing.assert_allclose(frame.xyz, scene["xyz"][i], atol=1e-5)
            np.testing.assert_array_equal(frame.label, scene["labels"][i])
            assert not frame.instance.any()
            assert 0 <= frame.t.min() and frame.t.max() < 1 / 20  # a 20 Hz sweep


def test_world_points_are_ego_pose_times_calibrated_sensor_times_the_stored_point(tmp_path):
    """Against scipy's reading of nuScenes' (w, x, y, z) quaternions, row by row."""
    layout = make_nuscenes_layout(tmp_path / "nuscenes", scenes=1, frames=3)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, _recipe(), layout["root"], "nuscenes", progress=False)
    log = LogReader(ws.log("scene-0001"))
    tables = layout["tables"]
    by_token = {t: {r["token"]: r for r in tables[t]} for t in ("ego_pose", "calibrated_sensor")}
    key_frames = [
        r for r in tables["sample_data"] if r["is_key_frame"] and "LIDAR" in r["filename"]
    ]
    origin = np.array(log.meta["import"]["world_origin"])
    for i, row in enumerate(key_frames):
        ego = nuscenes_rigid_reference(by_token["ego_pose"][row["ego_pose_token"]])
        cs = nuscenes_rigid_reference(by_token["calibrated_sensor"][row["calibrated_sensor_token"]])
        raw = np.fromfile(layout["root"] / row["filename"], dtype="<f4").reshape(-1, 5)[:, :3]
        world = (ego @ cs @ np.c_[raw, np.ones(len(raw))].T).T[:, :3] - origin
        frame = log[i]
        imported = frame.xyz.astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        np.testing.assert_allclose(imported, world, atol=1e-4)


def test_lidar_top_looks_right_of_the_car():
    """The release's LIDAR_TOP rotation read as (w, x, y, z): its x axis points to the car's
    right (-y of the ego), its y axis forward, its z axis up."""
    from bevbuild.importers.nuscenes import quaternion_matrix

    r = quaternion_matrix(NUSCENES_LIDAR_TOP["rotation"], None, "LIDAR_TOP")
    np.testing.assert_allclose(r @ [1, 0, 0], [0, -1, 0], atol=0.03)
    np.testing.assert_allclose(r @ [0, 1, 0], [1, 0, 0], atol=0.03)
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, 1], atol=0.03)


def test_unlabelled_key_frames_leave_gaps_and_scenes_can_be_chosen(tmp_path):
    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = np.arange(4) * 3.0
    scene = {
        "name": "scene-0103",
        "poses": poses,
        "xyz": [rng.normal(0, 10, (50, 3)).astype(np.float32) for _ in range(4)],
        "labels": [rng.integers(0, 32, 50).astype(np.uint8) for _ in range(4)],
        "timestamps": 1533151700.0 + 0.5 * np.arange(4),
        "labelled": [True, False, True, True],
    }
    other = dict(scene, name="scene-0916", labelled=[True] * 4)
    bare = dict(scene, name="scene-1077", labelled=[False] * 4)  # the test split's
    layout = write_nuscenes_layout(tmp_path / "nuscenes", [scene, other, bare])
    ws = Workspace(tmp_path / "ws")
    result = import_tree(ws, _recipe(), layout["root"], "nuscenes", ["scene-0103"], progress=False)
    assert [s["sequence"] for s in result["sequences"]] == ["scene-0103"]
    assert ws.sequences() == ["scene-0103"]
    log = LogReader(ws.log("scene-0103"))
    assert log.frame_ids.tolist() == [0, 2, 3]
    np.testing.assert_array_equal(log[1].label, scene["labels"][2])

    with pytest.warns(ImportLogsWarning, match=r"1 scene\(s\) without lidarseg labels"):
        result = import_tree(ws, _recipe(), layout["root"], "nuscenes", progress=False)
    assert ws.sequences() == ["scene-0103", "scene-0916"]
    with pytest.raises(BevbuildError, match="'scene-1077' has no labelled LIDAR_TOP key frame"):
        import_tree(ws, _recipe(), layout["root"], "nuscenes", ["scene-1077"], progress=False)


def test_memory_does_not_grow_with_the_number_of_scenes(tmp_path):
    """Peak traced memory of importing 8 scenes stays that of 2 (the tables are streamed and
    one sweep is held at a time)."""

    def peak(scenes: int) -> int:
        layout = make_nuscenes_layout(tmp_path / f"n{scenes}", scenes=scenes, points=20000)
        ws = Workspace(tmp_path / f"ws{scenes}")
        tracemalloc.start()
        import_tree(ws, _recipe(), layout["root"], "nuscenes", progress=False)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    peak(1)
    short, long = peak(2), peak(8)
    assert long < short + 2 * 20000 * 20, (short, long)


def test_the_direct_log_and_its_nuscenes_layout_accumulate_alike(town_log, tmp_path):
    """A procedural sequence written out as a nuScenes release (LIDAR_TOP's real calibration,
    ego poses on the ground in a global frame, µs timestamps, sweeps between key frames),
    imported and accumulated, gives the dataset of the log itself: the same samples, and the
    same observed cells (IoU >= 0.98) of x and x*."""
    from bevbuild.accumulate import accumulate
    from bevbuild.dataset import open_dataset

    frames = 40
    town = LogReader(town_log)
    # CARLA tags -> lidarseg indices (static.other where nuScenes has no class of its own)
    to_nuscenes = np.full(29, 29, np.uint8)
    for tags, index in (
        ((0,), 0), ((1, 24), 24), ((2,), 26), ((3, 4, 5, 6, 7, 8), 28), ((9,), 30),
        ((10,), 27), ((12,), 2), ((13,), 4), ((14,), 17), ((15,), 23), ((16,), 16),
        ((18,), 21), ((19,), 14), ((25,), 25),
    ):  # fmt: skip
        to_nuscenes[list(tags)] = index
    direct_ws, name = Workspace(tmp_path / "direct"), "scene-0001"
    scene = {"name": name, "poses": [], "xyz": [], "labels": [], "timestamps": []}
    with LogWriter(
        direct_ws.log(name), sequence=name, source="procedural", taxonomy="carla",
        sensor=town.meta["sensor"],
    ) as writer:  # fmt: skip
        for i in range(frames):
            f = town[i]
            writer.write_frame(f.frame, f.timestamp, f.pose, f.xyz, f.t, f.instance, f.label)
            scene["poses"].append(f.pose)
            scene["xyz"].append(f.xyz)
            scene["labels"].append(to_nuscenes[f.label])
            scene["timestamps"].append(1533151603.0 + f.timestamp)
    scene["poses"] = np.stack(scene["poses"])
    layout = write_nuscenes_layout(tmp_path / "nuscenes", [scene], version="v1.0-trainval")
    imported_ws = Workspace(tmp_path / "imported")
    import_tree(imported_ws, _recipe(), layout["root"], "nuscenes", progress=False)
    assert validate_log(imported_ws.log(name)) == []

    def dataset(ws, taxonomy):
        recipe = {
            "taxonomy": taxonomy,
            "splits": {"val": [name]},
            "accumulate": {
                "poses": "gt",
                "grid_size": 64,
                "resolution_m": 0.5,
                "past_horizon_m": 5.0,
                "future_horizon_m": 10.0,
                "spacing_m": 3.0,
            },
        }
        accumulate(ws, parse_recipe(recipe, "<test>"), progress=False)
        return open_dataset(ws.dataset("val"))

    direct, imported = dataset(direct_ws, "carla"), dataset(imported_ws, "nuscenes")
    assert validate_dataset(imported_ws.dataset("val")) == []
    assert len(direct) >= 5
    frames_of = lambda store: np.asarray(store.group["frame"][...]).tolist()  # noqa: E731
    assert frames_of(imported) == frames_of(direct)
    for which in (0, 1):  # x, x*
        inter = union = 0
        for i in range(len(direct)):
            a = direct.counts(i)[which].sum(-1) > 0
            b = imported.counts(i)[which].sum(-1) > 0
            inter += int((a & b).sum())
            union += int((a | b).sum())
        assert inter / union >= 0.98, (which, inter / union)


def test_shipped_taxonomy_maps_the_32_lidarseg_classes_onto_the_query_terms():
    tax = Taxonomy.load("nuscenes")
    assert tax.ids.tolist() == list(range(32))
    by_name = {c.name: c.levels for c in tax.classes}
    assert by_name["driveable-surface"] == ("road", "drivable", "static")
    assert by_name["sidewalk"] == ("side walk", "ground", "static")
    assert by_name["car"] == ("car", "vehicle", "dynamic")
    carla = Taxonomy.load("carla")
    for q in ("road", "sidewalk", "vegetation", "static", "drivable", "dynamic"):
        assert tax.membership(q).any(), q
        np.testing.assert_allclose(tax.query_embedding(q), carla.query_embedding(q), atol=1e-6)
    assert not tax.membership("road marking").any()  # nuScenes has no such class
    dynamic = {c.name for c, m in zip(tax.classes, tax.membership("dynamic"), strict=True) if m}
    assert {"adult", "child", "car", "truck", "bicycle", "ego-vehicle", "animal"} <= dynamic
    assert not dynamic & {"driveable-surface", "manmade", "vegetation", "barrier"}


def test_nuscenes_recipe_parses():
    recipe = load_recipe("nuscenes")
    assert recipe.taxonomy == "nuscenes"
    extent = recipe.accumulate.grid_size * recipe.accumulate.resolution_m
    assert recipe.accumulate.grid_size == 256 and extent == pytest.approx(51.2)
    assert recipe.eval_splits()


def test_meta_records_where_the_scene_came_from(tmp_path):
    layout = make_nuscenes_layout(tmp_path / "nuscenes", scenes=1)
    ws = Workspace(tmp_path / "ws")
    import_logs(ws, _recipe(), layout["root"] / "v1.0-mini", "nuscenes", progress=False)
    meta = json.loads((ws.log("scene-0001") / "meta.json").read_text())
    scene_token = layout["tables"]["scene"][0]["token"]
    assert meta["import"]["scene_token"] == scene_token
    assert meta["import"]["format"] == "nuscenes"


def test_shipped_embeddings_are_the_packaged_models():
    from bevbuild.taxonomy import embed_texts, load_sentence_model

    tax = Taxonomy.load("nuscenes")
    assert tax.embedding_model == "all-MiniLM-L6-v2"
    terms = tax.terms()
    fresh = embed_texts(terms, st_model=load_sentence_model("all-MiniLM-L6-v2"))
    shipped = np.stack([tax.term_embedding(t) for t in terms])
    np.testing.assert_allclose(fresh, shipped, atol=1e-5)
