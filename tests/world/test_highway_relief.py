"""Highways' relief: kerbs along the outer edges, embankments (cuts and fills) beyond the
verge, and everything beside the road standing on the land it is on; other worlds level."""

from __future__ import annotations

import numpy as np
import pytest

from bevbuild.carla_tags import (
    BUILDING,
    FENCE,
    POLE,
    ROAD,
    SIDEWALK,
    TERRAIN,
    VEGETATION,
    WALL,
)
from bevbuild.open3d_loader import open3d
from bevbuild.world.builder import WorldBuilder
from bevbuild.world.ground import KNEE_M, MAX_HEIGHT_M, SLOPE_RUN, VERGE_M, Embankments, Ground
from bevbuild.world.highway_dressing import KERB_HEIGHT, KERB_WIDTH, dress_highway
from bevbuild.world.lanes import lane_points
from bevbuild.world.roads import build_layout
from bevbuild.world.sequence import build_static_world
from bevbuild.world.surfaces import TERRAIN_DROP, markings, road_surfaces, terrain


def _highway(seed: int, scenario: str = "highway", seconds: float = 30.0):
    """The static world of a highway-style layout, built as build_static_world builds it,
    with the builder (whose ground is then the embankments)."""
    from bevbuild.world.verges import verge_edges

    layout = build_layout(scenario, seed, seconds, 120.0)
    wb = WorldBuilder(layout, Ground(seed), seed)
    road_surfaces(wb)
    markings(wb)
    if not layout.edges:
        layout.edges = verge_edges(wb)
    wb.road_grid = wb.occ.grid.copy()
    dress_highway(wb)
    terrain(wb)
    return layout, wb, wb.mb.build()


@pytest.fixture(scope="module")
def highway():
    return _highway(5)


o3d = open3d()


def _scene(mesh, labels):
    keep = np.isin(mesh.label, labels)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices),
        o3d.core.Tensor(mesh.triangles[keep].astype(np.uint32)),
    )
    return scene


def _surface_below(scene, xy, z_from=1000.0) -> np.ndarray:
    """z of the first surface straight below each (x, y) from z_from (nan: none)."""
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, z_from, -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), z_from - t, np.nan)


def _beside(layout, offsets):
    """Points `offsets` metres beyond each shoulder edge, every 2 m along it: (E, S, K, 2)."""
    out = []
    for e in layout.edges:
        if e.kind != "shoulder":
            continue
        s = np.arange(e.s0 + 1.0, e.s1 - 1.0, 2.0)
        lat = e.side * (e.offset + np.asarray(offsets))
        out.append(lane_points(e.lane, s[:, None], lat[None, :])[0])
    return np.concatenate(out)  # (S, K, 2)


def test_the_same_world_as_build_static_world_and_the_same_for_a_seed(highway):
    layout, _, mesh = highway
    again = build_static_world(build_layout("highway", 5, 30.0, 120.0), Ground(5), 5)
    for name in ("vertices", "triangles", "label", "instance"):
        assert np.array_equal(getattr(mesh, name), getattr(again, name)), name


def test_highway_shoulders_carry_a_kerb_with_a_top_and_faces(highway):
    layout, wb, mesh = highway
    length = sum(e.s1 - e.s0 for e in layout.edges if e.kind == "shoulder")
    tri = mesh.vertices[mesh.triangles[mesh.label == SIDEWALK]].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1) / 2
    up = np.abs(normal[:, 2]) > 0.95 * 2 * area
    # the top: about the shoulders' length (within the world) x the kerb's width
    assert 0.9 * length * KERB_WIDTH < area[up].sum() < 1.05 * length * KERB_WIDTH
    # faces: the road side's (KERB_HEIGHT above the road) and the back (above the terrain)
    side = (~up) & (np.abs(normal[:, 2]) < 0.05 * 2 * area)
    faces = area[side].sum()
    assert faces > 0.9 * length * (2 * KERB_HEIGHT + 2 * TERRAIN_DROP + 0.04)
    # the top stands KERB_HEIGHT above the ground the road follows
    top = tri[up].reshape(-1, 3)
    rise = top[:, 2] - wb.ground.ground.height(top[:, 0], top[:, 1])
    assert np.allclose(rise, KERB_HEIGHT, atol=1e-3)  # float32 vertices
    # and lies just beyond the road's edge: a kerb top seen from above is no road
    scene = _scene(mesh, [ROAD, SIDEWALK, TERRAIN])
    at = _beside(layout, [KERB_WIDTH / 2])[:, 0]
    z = _surface_below(scene, at)
    kerb = np.abs(z - wb.ground.ground.height(at[:, 0], at[:, 1]) - KERB_HEIGHT) < 1e-3
    assert kerb.mean() > 0.95


def test_embankments_cut_and_fill_beyond_a_level_verge(highway):
    layout, wb, mesh = highway
    scene = _scene(mesh, [TERRAIN])
    emb = wb.ground
    assert isinstance(emb, Embankments) and SLOPE_RUN[0] <= emb.run <= SLOPE_RUN[1]
    d = np.arange(0.5, 40.0, 0.5)
    pts = _beside(layout, d)
    z = _surface_below(scene, pts.reshape(-1, 2)).reshape(pts.shape[:2])
    plain = emb.ground.height(pts[..., 0], pts[..., 1]) - TERRAIN_DROP
    offset = z - plain
    ok = np.isfinite(offset).all(1)
    offset, z, pts = offset[ok], z[ok], pts[ok]
    # the terrain mesh follows the land model (1 m cells on the slopes: to 5 cm at the knees)
    land = emb.height(pts[..., 0], pts[..., 1]) - TERRAIN_DROP
    assert np.abs(z - land).max() < 0.05
    # level with the road on the verge, up to 4 m of cut or fill beyond it
    level = d < VERGE_M - KNEE_M * SLOPE_RUN[1] - 0.5
    assert np.abs(offset[:, level]).max() < 0.01
    far = offset[:, -1]
    assert far.max() > 1.0 and far.min() < -1.0  # both a cut and a fill
    assert np.abs(offset).max() < MAX_HEIGHT_M + 0.05
    # slopes of 1:2 to 1:3 at their steepest, with the road's own grade (5 %) on top
    grade = np.abs(np.diff(offset, axis=1)) / 0.5
    assert grade.max() < 1 / SLOPE_RUN[0] + 0.06
    mid = pts[:, np.searchsorted(d, VERGE_M + 2.0)]
    steep = grade.max(1)[np.abs(emb.stretch_height(mid[:, 0], mid[:, 1])) > 2.0]
    assert len(steep) > 10
    assert steep.min() > 1 / SLOPE_RUN[1] - 0.06


def _ground_at(scene, xy, reach=0.05) -> np.ndarray:
    """The highest ground within `reach` of each (x, y): a base on a road's very end stands
    on the road, not on the terrain a ray just beyond it finds."""
    around = [(0, 0), (reach, 0), (-reach, 0), (0, reach), (0, -reach)]
    return np.nanmax([_surface_below(scene, xy + np.array(o)) for o in around], axis=0)


def _bases(mesh, labels):
    """(x, y, z, label) of the bases of the objects of `labels` whose sides are vertical
    (prisms, boxes, slabs): each vertex with a vertex of its object straight above it and
    none below."""
    v = mesh.vertices.astype(np.float64)
    obj = np.isin(mesh.label, labels) & (mesh.instance > 0)
    idx = mesh.triangles[obj].reshape(-1)
    inst = np.repeat(mesh.instance[obj], 3).astype(np.int64)
    key = np.round(v[idx, :2] * 1000).astype(np.int64)
    _, col = np.unique(np.stack([inst, key[:, 0], key[:, 1]], 1), axis=0, return_inverse=True)
    col = col.reshape(-1)
    low = np.full(col.max() + 1, np.inf)
    np.minimum.at(low, col, v[idx, 2])
    high = np.full(col.max() + 1, -np.inf)
    np.maximum.at(high, col, v[idx, 2])
    first = np.unique(col, return_index=True)[1]  # one vertex per column
    base = high - low > 0.05
    label = np.repeat(mesh.label[obj], 3)[first]
    return v[idx[first], :2][base], low[base], label[base]


def test_objects_beside_a_highway_stand_on_the_land(highway):
    """Every pole, trunk, post, fence, wall and leg has its base in the ground (none floats,
    none is sunk); bushes sit on the land under them, on slopes too."""
    _, _, mesh = highway
    ground = _scene(mesh, [TERRAIN, ROAD])
    xy, bottom, label = _bases(mesh, [POLE, FENCE, WALL, BUILDING])
    # trees: their lowest vertices, the trunk's foot
    v = mesh.vertices.astype(np.float64)
    veg = (mesh.label == VEGETATION) & (mesh.instance > 0)
    order = np.argsort(mesh.instance[veg], kind="stable")
    _, first, n = np.unique(mesh.instance[veg][order], return_index=True, return_counts=True)
    per = np.split(mesh.triangles[veg][order], first[1:])  # each plant's triangles
    feet = []
    for tri in (t for t, k in zip(per, n, strict=True) if k != 80):  # 80: a bush's blob
        tv = v[np.unique(tri)]
        feet.append(tv[tv[:, 2] < tv[:, 2].min() + 1e-3])
    feet = np.concatenate(feet)
    xy = np.concatenate([xy, feet[:, :2]])
    bottom = np.concatenate([bottom, feet[:, 2]])
    label = np.concatenate([label, np.full(len(feet), VEGETATION)])
    gap = bottom - _ground_at(ground, xy)
    near = np.isfinite(gap) & (gap < 1.0)  # boards, arms and lamps high up are not bases
    assert near.sum() > 1000 and (label[near] == VEGETATION).sum() > 100
    floating = near & (gap > 1e-3)
    assert not floating.any(), (
        f"bases float above the ground: {xy[floating][:5]}, labels {label[floating][:5]}, "
        f"by {gap[floating][:5]}"
    )
    assert gap[near & (label != BUILDING)].min() > -0.5, "an object is sunk into the ground"
    # bushes (one lumpy blob each): their lowest point below the lowest ground at 0.7 of
    # their radius all round (the downhill side of one on a slope does not float)
    bush = [t for t, k in zip(per, n, strict=True) if k == 80]
    assert len(bush) > 50
    bv = np.stack([v[t].reshape(-1, 3) for t in bush])
    centre = bv[..., :2].mean(1)
    radius = (bv[..., 0].max(1) - bv[..., 0].min(1)) / 2
    a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = centre[:, None] + 0.7 * radius[:, None, None] * np.stack([np.cos(a), np.sin(a)], -1)
    lowest = _surface_below(ground, ring.reshape(-1, 2)).reshape(len(bush), -1).min(1)
    assert (bv[..., 2].min(1) < lowest).all(), "a bush floats above the ground"


@pytest.mark.parametrize("scenario", ["merge", "exit"])
def test_highway_env_highways_have_kerbs_and_embankments(scenario):
    layout, wb, mesh = _highway(0, scenario, 12.0)
    assert (mesh.label == SIDEWALK).any()
    terrain_v = mesh.vertices[np.unique(mesh.triangles[mesh.label == TERRAIN])].astype(float)
    offset = terrain_v[:, 2] + TERRAIN_DROP - wb.ground.ground.height(*terrain_v[:, :2].T)
    assert np.abs(offset).max() > 1.0


@pytest.mark.parametrize("scenario", ["town", "racetrack"])
def test_towns_and_open_land_stay_level_with_their_roads(scenario):
    seed = 3
    layout = build_layout(scenario, seed, 10.0, 60.0)
    ground = Ground(seed)
    mesh = build_static_world(layout, ground, seed)
    v = mesh.vertices[np.unique(mesh.triangles[mesh.label == TERRAIN])].astype(float)
    assert np.allclose(v[:, 2], ground.height(v[:, 0], v[:, 1]) - TERRAIN_DROP, atol=1e-4)
    if scenario == "racetrack":
        assert not (mesh.label == SIDEWALK).any()  # kerbs are a highway's
