"""The static 3D world: triangle meshes around a road layout, each triangle with its CARLA tag
and an instance id (0 for surfaces, one id per object).

Surfaces follow the ground height model: terrain sits 5 cm below the road so the road always
wins the ray, markings 1 cm above it, sidewalks on 15 cm curbs. Objects (buildings, trees,
poles, signs, traffic lights, fences, walls, guard rails, parked vehicles) are placed along
the road edges the layout names, and never on a road: a 2D occupancy raster of the roads
and of everything placed so far is checked before each one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ground import Ground
from .roads import DIRS, OPPOSITE, Edge, LineType, RoadLayout, lane_points

# CARLA 0.9.15 semantic tags
ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, TRAFFIC_LIGHT, TRAFFIC_SIGN = 1, 2, 3, 4, 5, 6, 7, 8
VEGETATION, TERRAIN, PEDESTRIAN, CAR, TRUCK, BUS, STATIC = 9, 10, 12, 14, 15, 16, 20
ROAD_MARKING, GROUND, BRIDGE, GUARD_RAIL = 24, 25, 26, 28

TERRAIN_DROP = 0.05  # terrain below the road surface
MARKING_LIFT = 0.01
CURB_HEIGHT = 0.15
# thickness of runs along roads (m): a fence's mesh panels, a wall, a guard rail's W-beam
RUN_THICKNESS = {FENCE: 0.05, WALL: 0.25, GUARD_RAIL: 0.1}
MARKING_WIDTH = {LineType.STRIPED: 0.12, LineType.CONTINUOUS: 0.12, LineType.CONTINUOUS_LINE: 0.15}


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32, world
    triangles: np.ndarray  # (T, 3) uint32
    label: np.ndarray  # (T,) uint16 CARLA tag
    instance: np.ndarray  # (T,) uint32, 0 for surfaces

    def __len__(self) -> int:
        return len(self.triangles)


class MeshBuilder:
    """Collects triangle soups with a label and instance per triangle."""

    def __init__(self, first_instance: int = 1):
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._label: list[np.ndarray] = []
        self._inst: list[np.ndarray] = []
        self._nv = 0
        self.next_instance = first_instance

    def new_instances(self, k: int) -> np.ndarray:
        ids = np.arange(self.next_instance, self.next_instance + k, dtype=np.uint32)
        self.next_instance += k
        return ids

    def add(self, vertices, triangles, label, instance=0) -> None:
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if not len(t):
            return
        self._v.append(v)
        self._t.append(t + self._nv)
        self._nv += len(v)
        self._label.append(np.broadcast_to(np.asarray(label, dtype=np.uint16), len(t)))
        self._inst.append(np.broadcast_to(np.asarray(instance, dtype=np.uint32), len(t)))

    def add_parts(self, parts, label_of_part, instance_of_object) -> None:
        """Add (V, T, owner, part) from a primitive; labels per part, instances per owner."""
        v, t, owner, part = parts
        self.add(v, t, np.asarray(label_of_part)[part], np.asarray(instance_of_object)[owner])

    def build(self) -> Mesh:
        if not self._t:
            return Mesh(
                np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32),
                np.zeros(0, np.uint16), np.zeros(0, np.uint32),
            )  # fmt: skip
        return Mesh(
            np.concatenate(self._v).astype(np.float32),
            np.concatenate(self._t).astype(np.uint32),
            np.concatenate(self._label),
            np.concatenate(self._inst),
        )


# ---- primitives: many objects at once; each returns (V, T, owner per triangle) ---------------

_BOX_V = np.array(
    [[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64
)
_BOX_T = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ]
)  # fmt: skip


def _rot(yaw) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(yaw), np.sin(yaw)


def boxes(cx, cy, z0, z1, length, width, yaw=0.0):
    """Oriented boxes: centre (cx, cy), from z0 to z1, `length` along yaw."""
    cx, cy, z0, z1, length, width, yaw = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, z0, z1, length, width, yaw))
    )
    k = cx.size
    c, s = _rot(yaw.reshape(-1, 1))
    lx = _BOX_V[:, 0] * length.reshape(-1, 1)
    ly = _BOX_V[:, 1] * width.reshape(-1, 1)
    x = cx.reshape(-1, 1) + c * lx - s * ly
    y = cy.reshape(-1, 1) + s * lx + c * ly
    z = z0.reshape(-1, 1) + _BOX_V[:, 2] * (z1 - z0).reshape(-1, 1)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    t = (_BOX_T[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), 12)


def prisms(cx, cy, z0, z1, radius, sides: int = 8):
    """Vertical n-gon prisms (poles, trunks, pedestrians), with a top cap."""
    cx, cy, z0, z1, radius = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, z0, z1, radius))
    )
    k = cx.size
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    px = cx.reshape(-1, 1) + radius.reshape(-1, 1) * np.cos(a)
    py = cy.reshape(-1, 1) + radius.reshape(-1, 1) * np.sin(a)
    bottom = np.stack([px, py, np.broadcast_to(z0.reshape(-1, 1), px.shape)], -1)
    top = np.stack([px, py, np.broadcast_to(z1.reshape(-1, 1), px.shape)], -1)
    v = np.concatenate([bottom, top], 1).reshape(-1, 3)
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1)])
    cap = np.stack(
        [np.full(sides - 2, sides), np.arange(1, sides - 1) + sides, np.arange(2, sides) + sides], 1
    )
    t1 = np.concatenate([side, cap])
    t = (t1[None] + 2 * sides * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), len(t1))


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
         [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    mid: dict = {}
    faces = []
    for a, b, c in f:
        ids = []
        for u, w in ((a, b), (b, c), (c, a)):
            key = (min(u, w), max(u, w))
            if key not in mid:
                m = verts[u] + verts[w]
                verts.append(m / np.linalg.norm(m))
                mid[key] = len(verts) - 1
            ids.append(mid[key])
        ab, bc, ca = ids
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


_SPHERE_V, _SPHERE_T = _icosphere()  # 42 vertices, 80 triangles


def blobs(cx, cy, cz, rx, ry, rz, rng: np.random.Generator, lumpiness: float = 0.18):
    """Lumpy ellipsoids (tree crowns, bushes)."""
    cx, cy, cz, rx, ry, rz = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (cx, cy, cz, rx, ry, rz))
    )
    k = cx.size
    n = len(_SPHERE_V)
    jitter = 1 + lumpiness * (rng.random((k, n)) - 0.5)
    unit = _SPHERE_V[None] * jitter[..., None]
    v = np.stack(
        [
            cx.reshape(-1, 1) + rx.reshape(-1, 1) * unit[..., 0],
            cy.reshape(-1, 1) + ry.reshape(-1, 1) * unit[..., 1],
            cz.reshape(-1, 1) + rz.reshape(-1, 1) * unit[..., 2],
        ],
        -1,
    ).reshape(-1, 3)
    t = (_SPHERE_T[None] + n * np.arange(k)[:, None, None]).reshape(-1, 3)
    return v, t, np.repeat(np.arange(k), len(_SPHERE_T))


def strip_triangles(k: int, m: int) -> np.ndarray:
    """Triangles of k strips of m x 2 vertices (vertex (i, j, side) at (i*m + j)*2 + side)."""
    j = np.arange(m - 1)
    a = j * 2
    quad = np.concatenate([np.stack([a, a + 1, a + 3], 1), np.stack([a, a + 3, a + 2], 1)])
    return (quad[None] + 2 * m * np.arange(k)[:, None, None]).reshape(-1, 3)


def surface_strip(ground: Ground, lane, s, lat0, lat1, lift=0.0):
    """Ribbons on the ground between laterals lat0 and lat1 along a lane, s: (k, m)."""
    s = np.atleast_2d(s)
    k, m = s.shape
    xy0, _ = lane_points(lane, s, lat0)
    xy1, _ = lane_points(lane, s, lat1)
    xy = np.stack([xy0, xy1], 2)  # (k, m, 2, 2)
    z = ground.height(xy[..., 0], xy[..., 1]) + lift
    v = np.concatenate([xy, z[..., None]], -1).reshape(-1, 3)
    return v, strip_triangles(k, m)


def wall_strip(ground: Ground, lane, s, lat, z0, z1):
    """Vertical ribbons at lateral `lat` along a lane from ground+z0 to ground+z1, s: (k, m)."""
    s = np.atleast_2d(s)
    k, m = s.shape
    xy, _ = lane_points(lane, s, lat)
    g = ground.height(xy[..., 0], xy[..., 1])
    lo = np.concatenate([xy, (g + z0)[..., None]], -1)
    hi = np.concatenate([xy, (g + z1)[..., None]], -1)
    v = np.stack([lo, hi], 2).reshape(-1, 3)
    return v, strip_triangles(k, m)


def wall_slab(ground: Ground, lane, s, lat, z0, z1, thickness):
    """A run with thickness: both faces at lat ± thickness / 2, its top, and its two ends."""
    h = thickness / 2
    parts = [
        wall_strip(ground, lane, s, lat - h, z0, z1),
        wall_strip(ground, lane, s, lat + h, z0, z1),
        surface_strip(ground, lane, s, lat - h, lat + h, z1),
    ]
    s = np.atleast_2d(s)
    ends = np.concatenate([s[:, :1], s[:, :1], s[:, -1:], s[:, -1:]], 1)  # (k, 4): two per end
    xy0, _ = lane_points(lane, ends, lat - h)
    xy1, _ = lane_points(lane, ends, lat + h)
    g = ground.height(xy0[..., 0], xy0[..., 1])
    z = np.where(np.arange(4) % 2 == 0, z0, z1) + g
    quad = np.stack([xy0, xy1], 2)  # (k, 4, 2, 2): per end, bottom/top rows, two faces
    v = np.concatenate([quad, np.broadcast_to(z[..., None, None], (*z.shape, 2, 1))], -1)
    v = v.reshape(-1, 3)  # per strip: 8 vertices (end a bottom 0,1, top 2,3; end b 4..7)
    cap = np.array([[0, 1, 3], [0, 3, 2], [4, 5, 7], [4, 7, 6]])
    t = (cap[None] + 8 * np.arange(s.shape[0])[:, None, None]).reshape(-1, 3)
    parts.append((v, t))
    vs, ts, n = [], [], 0
    for pv, pt in parts:
        vs.append(pv)
        ts.append(pt + n)
        n += len(pv)
    return np.concatenate(vs), np.concatenate(ts)


def samples(s0: float, s1: float, step: float) -> np.ndarray:
    n = max(2, int(math.ceil((s1 - s0) / step)) + 1)
    return np.linspace(s0, s1, n)


def lane_step(lane) -> float:
    """Sampling step along a lane: finer on tight curves."""
    from .roads import lane_radius

    r = lane_radius(lane)
    return 2.0 if r > 200 else max(0.5, min(2.0, r / 12))


# ---- vehicle and pedestrian templates (shared with the traffic) -----------------------------

VEHICLE_SIZE = {CAR: (4.5, 1.85, 1.5), TRUCK: (8.5, 2.5, 3.5), BUS: (12.0, 2.55, 3.2)}
PEDESTRIAN_HEIGHT = 1.75
SIZE = {**VEHICLE_SIZE, PEDESTRIAN: (0.5, 0.5, PEDESTRIAN_HEIGHT)}


def body_parts(label: int) -> np.ndarray:
    """(2, 6) boxes of a vehicle or pedestrian: centre x, centre y, z0, z1, length, width, in
    its own frame (x forward, y left, z up from the ground). Two boxes each (a zero box pads)."""
    length, width, height = SIZE[label]
    if label == CAR:
        parts = [
            (0, 0, 0.28, 0.95, length, width),
            (-0.05 * length, 0, 0.95, height, 0.55 * length, 0.9 * width),
        ]
    elif label == TRUCK:
        cab = 2.2
        parts = [
            (length / 2 - cab / 2, 0, 0.45, 3.0, cab, width),
            (-cab / 2 - 0.1, 0, 0.9, height, length - cab - 0.2, width),
        ]
    elif label == BUS:
        parts = [(0, 0, 0.35, height, length, width), (0, 0, 0, 0, 0, 0)]
    else:  # a walking person: body and head
        parts = [(0, 0, 0.0, 1.5, 0.45, 0.32), (0.02, 0, 1.5, height, 0.22, 0.2)]
    return np.array(parts, dtype=np.float64)


def vehicle_template(label: int):
    """Vertices (own frame) and triangles of a vehicle's boxes, for parked ones."""
    p = body_parts(label)
    p = p[p[:, 4] > 0]
    v, t, _ = boxes(p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4], p[:, 5])
    return v, t


# ---- the world ------------------------------------------------------------------------------


class Occupancy:
    """A 2D raster of what is taken (roads, objects), to keep objects apart."""

    def __init__(self, extent, resolution: float):
        self.x0, self.y0 = extent[0], extent[1]
        self.res = resolution
        self.w = int(math.ceil((extent[2] - extent[0]) / resolution)) + 1
        self.h = int(math.ceil((extent[3] - extent[1]) / resolution)) + 1
        self.grid = np.zeros((self.h, self.w), dtype=bool)

    def _ij(self, x, y):
        j = np.floor((np.asarray(x) - self.x0) / self.res).astype(np.int64)
        i = np.floor((np.asarray(y) - self.y0) / self.res).astype(np.int64)
        inside = (i >= 0) & (i < self.h) & (j >= 0) & (j < self.w)
        return i, j, inside

    def mark(self, x, y) -> None:
        i, j, ok = self._ij(x, y)
        self.grid[i[ok], j[ok]] = True

    def any(self, x, y) -> bool:
        """True when any point is taken or outside the world."""
        i, j, ok = self._ij(x, y)
        return bool((~ok).any() or self.grid[i[ok], j[ok]].any())

    def taken(self, x, y) -> np.ndarray:
        i, j, ok = self._ij(x, y)
        out = np.ones(np.shape(x), dtype=bool)
        out[ok] = self.grid[i[ok], j[ok]]
        return out


def _rect_points(cx, cy, length, width, yaw, step=1.0):
    u = np.linspace(-0.5, 0.5, max(2, int(length / step) + 2)) * length
    v = np.linspace(-0.5, 0.5, max(2, int(width / step) + 2)) * width
    uu, vv = np.meshgrid(u, v)
    c, s = math.cos(yaw), math.sin(yaw)
    return cx + c * uu - s * vv, cy + s * uu + c * vv


class WorldBuilder:
    """Builds the static mesh of a layout."""

    def __init__(self, layout: RoadLayout, ground: Ground, seed: int):
        self.layout = layout
        self.ground = ground
        self.seed = seed
        self.mb = MeshBuilder()
        ext = layout.extent
        area = (ext[2] - ext[0]) * (ext[3] - ext[1])
        self.occ = Occupancy(ext, max(0.5, math.sqrt(area / 6e6)))
        self.lanes = [(i, lane) for i, lane in layout.lanes() if self._inside(lane)]

    def rng(self, tag: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 0x5C, tag])

    def _inside(self, lane) -> bool:
        x0, y0, x1, y1 = self.layout.extent
        xy, _ = lane_points(lane, np.linspace(0, lane.length, 9))
        return bool(((xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)).any())

    def _clip_s(self, lane, s0=0.0, s1=None, margin=0.0):
        """s samples of a lane inside the world extent (None when none)."""
        s1 = lane.length if s1 is None else s1
        s = samples(s0, s1, lane_step(lane))
        xy, _ = lane_points(lane, s)
        x0, y0, x1, y1 = self.layout.extent
        ok = (xy[:, 0] > x0 + margin) & (xy[:, 0] < x1 - margin)
        ok &= (xy[:, 1] > y0 + margin) & (xy[:, 1] < y1 - margin)
        if ok.sum() < 2:
            return None
        idx = np.flatnonzero(ok)
        return s[idx[0] : idx[-1] + 1]

    # ---- surfaces --------------------------------------------------------------------------

    def roads(self) -> None:
        g, mb = self.ground, self.mb
        for _, lane in self.lanes:
            s = self._clip_s(lane)
            if s is None:
                continue
            half = lane.width / 2 + 0.05  # overlap the neighbour lane: no cracks on curves
            mb.add(*surface_strip(g, lane, s, -half, half), ROAD)
            self._mark_lane(lane, s, -half, half)
        for lane, s0, s1, lat0, lat1 in self.layout.strips:
            s = self._clip_s(lane, s0, s1)
            if s is None:
                continue
            mb.add(*surface_strip(g, lane, s, lat0, lat1), ROAD)
            self._mark_lane(lane, s, lat0, lat1)
        for it in self.layout.intersections:
            x0, x1 = it.center[0] - it.ext["W"], it.center[0] + it.ext["E"]
            y0, y1 = it.center[1] - it.ext["S"], it.center[1] + it.ext["N"]
            self._patch(x0, y0, x1, y1, 0.0, ROAD)
            xx, yy = np.meshgrid(np.arange(x0, x1, 0.5), np.arange(y0, y1, 0.5))
            self.occ.mark(xx, yy)

    def _mark_lane(self, lane, s, lat0, lat1) -> None:
        ss = np.arange(s[0], s[-1], self.occ.res)
        lats = np.linspace(lat0, lat1, max(2, int(abs(lat1 - lat0) / self.occ.res) + 2))
        xy, _ = lane_points(lane, ss[:, None], lats[None, :])
        self.occ.mark(xy[..., 0], xy[..., 1])

    def _patch(self, x0, y0, x1, y1, lift, label, step=4.0) -> None:
        """A flat-topped patch over [x0, x1] x [y0, y1], following the ground."""
        xs = np.linspace(x0, x1, max(2, int((x1 - x0) / step) + 2))
        ys = np.linspace(y0, y1, max(2, int((y1 - y0) / step) + 2))
        xx, yy = np.meshgrid(xs, ys)
        zz = self.ground.height(xx, yy) + lift
        self.mb.add(np.stack([xx, yy, zz], -1), _grid_triangles(len(ys), len(xs)), label)

    def markings(self) -> None:
        g, mb = self.ground, self.mb
        dash, gap = self.layout.dash
        for index, lane in self.lanes:
            if index in self.layout.no_markings:
                continue
            for side, kind in enumerate(lane.line_types[:2]):
                if kind == LineType.NONE:
                    continue
                lat = (side - 0.5) * lane.width
                half = MARKING_WIDTH.get(kind, 0.12) / 2
                if kind == LineType.STRIPED:
                    starts = np.arange(0.0, lane.length - dash, dash + gap)
                    if not len(starts):
                        continue
                    m = max(2, int(math.ceil(dash / lane_step(lane))) + 1)
                    s = starts[:, None] + np.linspace(0, dash, m)[None]
                    s = self._keep_inside(lane, s)
                    if s is None:
                        continue
                else:
                    s = self._clip_s(lane)
                    if s is None:
                        continue
                mb.add(
                    *surface_strip(g, lane, s, lat - half, lat + half, MARKING_LIFT), ROAD_MARKING
                )

    def _keep_inside(self, lane, s):
        xy, _ = lane_points(lane, s[:, 0])
        x0, y0, x1, y1 = self.layout.extent
        ok = (xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)
        return s[ok] if ok.any() else None

    def terrain(self) -> None:
        """Terrain over the world, 5 cm under the roads; cells far from every road are left out."""
        x0, y0, x1, y1 = self.layout.extent
        step = 4.0
        xs = np.arange(x0, x1 + step, step)
        ys = np.arange(y0, y1 + step, step)
        xx, yy = np.meshgrid(xs, ys)
        zz = self.ground.height(xx, yy) - TERRAIN_DROP
        tri = _grid_triangles(len(ys), len(xs))
        # keep quads within reach of the roads (the sensor never sees further)
        from scipy.ndimage import distance_transform_edt

        coarse = self._coarse_roads(step)
        dist = distance_transform_edt(~coarse) * step
        keep_cell = dist[:-1, :-1] < 150.0
        keep = np.concatenate([keep_cell.reshape(-1), keep_cell.reshape(-1)])
        self.mb.add(np.stack([xx, yy, zz], -1), tri[keep], TERRAIN)

    def _coarse_roads(self, step: float) -> np.ndarray:
        occ = self.occ
        f = max(1, int(round(step / occ.res)))
        h, w = occ.grid.shape
        x0, y0, x1, y1 = self.layout.extent
        nx = len(np.arange(x0, x1 + step, step))
        ny = len(np.arange(y0, y1 + step, step))
        pad = np.zeros((ny * f, nx * f), dtype=bool)
        pad[: min(h, ny * f), : min(w, nx * f)] = occ.grid[: ny * f, : nx * f]
        return pad.reshape(ny, f, nx, f).any(axis=(1, 3))

    # ---- objects ----------------------------------------------------------------------------

    def edge_points(self, edge: Edge, s, d):
        """Positions d metres outward of an edge at s, and the lane heading there."""
        xy, h = lane_points(edge.lane, s, edge.side * (edge.offset + np.asarray(d)))
        return xy, h

    def place_box(self, cx, cy, length, width, yaw, z0, z1, label, margin=0.3) -> int | None:
        """One box object if its footprint is free; returns its instance id."""
        px, py = _rect_points(cx, cy, length + 2 * margin, width + 2 * margin, yaw)
        if self.occ.any(px, py):
            return None
        self.occ.mark(px, py)
        inst = self.mb.new_instances(1)
        self.mb.add_parts(
            (*boxes(cx, cy, z0, z1, length, width, yaw), np.zeros(12, int)), [label], inst
        )
        return int(inst[0])

    def trees(self, x, y, rng, scale=1.0, check=True) -> None:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if check and len(x):
            free = ~self.occ.taken(x, y)
            x, y = x[free], y[free]
        k = len(x)
        if not k:
            return
        trunk_h = rng.uniform(2.0, 3.5, k) * scale
        crown = rng.uniform(1.8, 3.4, k) * scale
        z = self.ground.height(x, y)
        inst = self.mb.new_instances(k)
        v, t, o = prisms(x, y, z - 0.2, z + trunk_h + crown * 0.5, rng.uniform(0.14, 0.25, k), 6)
        self.mb.add(v, t, VEGETATION, inst[o])
        v, t, o = blobs(x, y, z + trunk_h + crown * 0.7, crown, crown, crown * 0.85, rng)
        self.mb.add(v, t, VEGETATION, inst[o])
        self.occ.mark(x, y)

    def bushes(self, x, y, rng) -> None:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if len(x):
            free = ~self.occ.taken(x, y)
            x, y = x[free], y[free]
        k = len(x)
        if not k:
            return
        r = rng.uniform(0.7, 1.6, k)
        z = self.ground.height(x, y)
        inst = self.mb.new_instances(k)
        v, t, o = blobs(x, y, z + r * 0.5, r, r * rng.uniform(0.8, 1.3, k), r * 0.8, rng, 0.3)
        self.mb.add(v, t, VEGETATION, inst[o])

    def poles(self, x, y, height, label=POLE, radius=0.1) -> np.ndarray:
        x, y = np.asarray(x, float), np.asarray(y, float)
        z = self.ground.height(x, y)
        inst = self.mb.new_instances(len(x))
        v, t, o = prisms(x, y, z - 0.1, z + height, radius, 6)
        self.mb.add(v, t, label, inst[o])
        self.occ.mark(x, y)
        return inst

    def street_lights(self, x, y, heading_to_road, height) -> None:
        """Poles with an arm over the road and a lamp head, all `pole`."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        if not len(x):
            return
        inst = self.poles(x, y, height, radius=0.11)
        z = self.ground.height(x, y) + height
        arm = 1.6
        ax = x + np.cos(heading_to_road) * arm / 2
        ay = y + np.sin(heading_to_road) * arm / 2
        v, t, o = boxes(ax, ay, z - 0.12, z, arm, 0.1, heading_to_road)
        self.mb.add(v, t, POLE, inst[o])
        hx = x + np.cos(heading_to_road) * arm
        hy = y + np.sin(heading_to_road) * arm
        v, t, o = boxes(hx, hy, z - 0.3, z - 0.05, 0.7, 0.3, heading_to_road)
        self.mb.add(v, t, POLE, inst[o])

    def signs(self, x, y, facing, rng, height=2.4) -> None:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if not len(x):
            return
        inst = self.poles(x, y, height, radius=0.05)
        z = self.ground.height(x, y) + height
        size = rng.uniform(0.6, 0.9, len(x))
        v, t, o = boxes(x, y, z - size * 0.2, z + size * 0.8, 0.06, size, facing)
        self.mb.add(v, t, TRAFFIC_SIGN, inst[o])

    def buildings_along(self, edge: Edge, start_d: float, rng, max_depth=22.0) -> None:
        """A row of buildings facing an edge, `start_d` beyond it."""
        s = edge.s0 + rng.uniform(0, 4)
        while s < edge.s1 - 6:
            width = float(rng.uniform(10, 28))
            s_mid = s + width / 2
            if s_mid > edge.s1 - 3:
                break
            if rng.random() < 0.12:  # an empty lot
                s += width + float(rng.uniform(1, 6))
                continue
            depth = float(rng.uniform(9, max_depth))
            floors = int(rng.choice([1, 2, 2, 3, 3, 4, 5, 6, 8, 10, 14]))
            height = floors * 3.2 + float(rng.uniform(0.3, 1.5))
            (cx, cy), yaw = self.edge_points(edge, s_mid, start_d + depth / 2)
            width_here = min(width, edge.s1 - s - 1)
            corners = _rect_points(cx, cy, width_here, depth, yaw, step=width_here)
            z0 = float(self.ground.height(*corners).min()) - 0.5
            placed = self.place_box(
                cx, cy, width_here, depth, float(yaw), z0, z0 + 0.5 + height, BUILDING
            )
            if placed is not None:
                top = float(self.ground.height(*corners).max())
                self._facade(cx, cy, width_here, depth, float(yaw), z0, top, height, placed, rng)
            if placed is not None and rng.random() < 0.3:
                # a rear wing: an L-shaped footprint
                wing_w = width_here * float(rng.uniform(0.3, 0.5))
                wing_d = float(rng.uniform(6, 14))
                sign = rng.choice([-1, 1])
                (wx, wy), _ = self.edge_points(
                    edge,
                    s_mid + sign * (width_here - wing_w) / 2,
                    start_d + depth + wing_d / 2 - 0.5,
                )
                px, py = _rect_points(wx, wy, wing_w, wing_d - 1.0, float(yaw))
                if not self.occ.any(px, py):
                    self.occ.mark(px, py)
                    h2 = max(3.5, height * float(rng.uniform(0.4, 1.0)))
                    v, t, _ = boxes(wx, wy, z0, z0 + 0.5 + h2, wing_w, wing_d, float(yaw))
                    self.mb.add(v, t, BUILDING, placed)
            s += width + float(rng.uniform(0.5, 6))

    def _facade(self, cx, cy, length, width, yaw, z0, ground_top, height, inst, rng) -> None:
        """Relief that real facades have and scan matching needs: a plinth course and a band
        above the ground floor, each standing a little proud of the walls."""
        plinth = ground_top + float(rng.uniform(0.4, 1.2))
        band = ground_top + float(rng.uniform(3.0, 4.2))
        proud = float(rng.uniform(0.15, 0.35))
        parts = [(z0, plinth)]
        if height > band - ground_top + 1.0:
            parts.append((band, band + float(rng.uniform(0.25, 0.5))))
        for lo, hi in parts:
            v, t, _ = boxes(cx, cy, lo, hi, length + 2 * proud, width + 2 * proud, yaw)
            self.mb.add(v, t, BUILDING, inst)

    def off_road(self, xy: np.ndarray) -> np.ndarray:
        """(...) bool: points (..., 2) on no road (outside the world counts as off road)."""
        i, j, ok = self.occ._ij(xy[..., 0], xy[..., 1])
        out = np.ones(i.shape, dtype=bool)
        out[ok] = ~self.road_grid[i[ok], j[ok]]
        return out

    def vertical_run(
        self,
        edge: Edge,
        d,
        z0,
        z1,
        label,
        post_every=0.0,
        s0=None,
        s1=None,
        post=(0.1, 0.0),
        off_road=True,
    ):
        """A fence, wall or rail along an edge, RUN_THICKNESS[label] thick, with posts every
        `post_every` metres; post = (size, offset outward of the run's centre line). With
        `off_road` the run is cut where it would cross a road (a ramp leaving the edge)."""
        s0 = edge.s0 if s0 is None else s0
        s1 = edge.s1 if s1 is None else s1
        s = self._clip_s(edge.lane, s0, s1)
        if s is None:
            return
        inst = self.mb.new_instances(1)
        lat = edge.side * (edge.offset + d)
        half = RUN_THICKNESS[label] / 2
        free = np.ones(len(s), dtype=bool)
        if off_road:  # on a road at its centre line and 1 m further out: it crosses one (the
            # raster's cells reach past the edge of the road the run follows)
            free = self.off_road(lane_points(edge.lane, s, lat)[0])
            free |= self.off_road(lane_points(edge.lane, s, lat + edge.side * 1.0)[0])
        for a, b in _runs(free):
            if b - a >= 2:
                slab = wall_slab(self.ground, edge.lane, s[a:b], lat, z0, z1, 2 * half)
                self.mb.add(*slab, label, inst)
        xy, h = lane_points(edge.lane, s[free], lat)
        self.occ.mark(xy[:, 0], xy[:, 1])
        if post_every > 0:
            size, offset = post
            ps = np.arange(s[0], s[-1], post_every)
            ps = ps[free[np.clip(np.searchsorted(s, ps), 0, len(s) - 1)]]
            (pxy), ph = lane_points(edge.lane, ps, lat + edge.side * offset)
            pz = self.ground.height(pxy[:, 0], pxy[:, 1])
            v, t, _ = boxes(pxy[:, 0], pxy[:, 1], pz - 0.1, pz + z1 + 0.05, size, size, ph)
            self.mb.add(v, t, label, inst)

    def scatter_trees(self, density_per_ha: float, rng, near: float = 140.0) -> None:
        """Trees scattered over free land near the roads (parks, verges, back yards)."""
        x0, y0, x1, y1 = self.layout.extent
        area_ha = (x1 - x0) * (y1 - y0) / 1e4
        k = rng.poisson(density_per_ha * area_ha)
        x = rng.uniform(x0 + 3, x1 - 3, k)
        y = rng.uniform(y0 + 3, y1 - 3, k)
        coarse = self._coarse_roads(8.0)
        from scipy.ndimage import distance_transform_edt

        dist = distance_transform_edt(~coarse) * 8.0
        i = np.clip(((y - y0) / 8.0).astype(int), 0, dist.shape[0] - 1)
        j = np.clip(((x - x0) / 8.0).astype(int), 0, dist.shape[1] - 1)
        keep = (dist[i, j] < near) & (dist[i, j] > 3)
        taken = np.zeros(k, bool)
        for dx in (-2.0, 0.0, 2.0):
            for dy in (-2.0, 0.0, 2.0):
                taken |= self.occ.taken(x + dx, y + dy)
        keep &= ~taken
        self.trees(x[keep], y[keep], rng, scale=float(rng.uniform(0.9, 1.3)))

    # ---- dressing by style ------------------------------------------------------------------

    def town(self) -> None:
        lay, g, mb = self.layout, self.ground, self.mb
        sw = lay.sidewalk_width
        rng = self.rng(1)
        curbs = [e for e in lay.edges if e.kind == "curb"]
        # sidewalks: a slab on a 15 cm curb beyond every street edge
        for e in curbs:
            s = self._clip_s(e.lane, e.s0, e.s1)
            if s is None:
                continue
            a, b = e.side * e.offset, e.side * (e.offset + sw)
            mb.add(*surface_strip(g, e.lane, s, a, b, CURB_HEIGHT), SIDEWALK)
            mb.add(*wall_strip(g, e.lane, s, a, -0.02, CURB_HEIGHT), SIDEWALK)
            mb.add(*wall_strip(g, e.lane, s, b, -TERRAIN_DROP - 0.02, CURB_HEIGHT), SIDEWALK)
            self._mark_lane(e.lane, s, min(a, b), max(a, b))
        for it in lay.intersections:
            self._intersection(it)
        # street furniture along the sidewalks
        for e in curbs:
            if e.s1 - e.s0 < 8:
                continue
            if e.s1 - e.s0 > 25:
                s = np.arange(e.s0 + rng.uniform(4, 16), e.s1 - 4, rng.uniform(26, 36))
                xy, h = self.edge_points(e, s, 0.45)
                toward_road = h - e.side * np.pi / 2
                self.street_lights(xy[:, 0], xy[:, 1], toward_road, rng.uniform(7.0, 8.5))
            if rng.random() < 0.75:
                s = np.arange(e.s0 + rng.uniform(3, 8), e.s1 - 3, rng.uniform(8, 14))
                xy, _ = self.edge_points(e, s, sw - 0.8)
                self.trees(xy[:, 0], xy[:, 1], rng, check=False)  # tree pits in the sidewalk
            if rng.random() < 0.35:
                s = e.s0 + rng.uniform(5, max(6, e.s1 - e.s0 - 5))
                xy, h = self.edge_points(e, [s], 0.5)
                self.signs(xy[:, 0], xy[:, 1], h, rng)
            self._furniture(e, rng)
        # parked cars on the parking strips
        for lane, s0, s1, lat0, lat1 in lay.strips:
            s = s0 + 6 + np.cumsum(rng.uniform(5.6, 7.5, int((s1 - s0) / 5.6) + 1))
            s = s[(s < s1 - 6) & (rng.random(len(s)) < 0.6)]
            if not len(s):
                continue
            xy, h = lane_points(lane, s, (lat0 + lat1) / 2)
            truck = rng.random(len(s)) < 0.08
            for k in range(len(s)):
                label = TRUCK if truck[k] else CAR
                self._vehicle(xy[k, 0], xy[k, 1], float(h[k]), label)
        # buildings, hedges, walls beyond the sidewalks
        for e in curbs:
            if e.s1 - e.s0 < 12:
                continue
            setback = float(rng.uniform(0.5, 6.0))
            self.buildings_along(e, sw + setback, rng)
            if setback > 2.0 and rng.random() < 0.7:
                d = sw + setback / 2
                kind = rng.random()
                if kind < 0.5:
                    s = self._clip_s(e.lane, e.s0 + 2, e.s1 - 2)
                    if s is not None:
                        self._hedge(e, s, d)
                elif kind < 0.75:
                    h = float(rng.uniform(0.7, 1.8))
                    self.vertical_run(e, d, 0.0, h, WALL, 0.0, e.s0 + 3, e.s1 - 3)
                else:
                    h = float(rng.uniform(1.0, 1.8))
                    self.vertical_run(e, d, 0.0, h, FENCE, 2.5, e.s0 + 3, e.s1 - 3)
        self.scatter_trees(2.5, rng, near=120.0)

    # street furniture: (label, length, width, height, distance from the curb or None for
    # the back of the sidewalk)
    FURNITURE = (
        (STATIC, 1.8, 0.6, 0.9, None),  # bench
        (STATIC, 0.6, 0.6, 1.1, 0.5),  # litter bin
        (STATIC, 1.2, 1.2, 0.7, None),  # planter
        (POLE, 0.2, 0.2, 0.9, 0.35),  # bollard
        (STATIC, 0.5, 0.4, 1.3, None),  # utility box
        (STATIC, 3.5, 1.6, 2.6, None),  # bus shelter
    )

    def _furniture(self, e: Edge, rng) -> None:
        """Benches, bins, planters, bollards and shelters along a sidewalk."""
        sw = self.layout.sidewalk_width
        s = e.s0 + 2 + np.cumsum(rng.uniform(6, 22, int((e.s1 - e.s0) / 6) + 1))
        for sk in s[s < e.s1 - 2]:
            kind = int(rng.choice(len(self.FURNITURE), p=[0.22, 0.25, 0.15, 0.25, 0.1, 0.03]))
            label, length, width, height, d = self.FURNITURE[kind]
            d = sw - width / 2 - 0.2 if d is None else d
            (xy), h = self.edge_points(e, np.array([sk]), d)
            z = float(self.ground.height(xy[0, 0], xy[0, 1])) + CURB_HEIGHT
            self.place_box(
                xy[0, 0], xy[0, 1], length, width, float(h[0]), z - 0.1, z + height, label, 0.1
            )

    def _hedge(self, e: Edge, s, d) -> None:
        lat = e.side * (e.offset + d)
        inst = self.mb.new_instances(1)
        for lat_o in (lat - 0.4, lat + 0.4):
            self.mb.add(*wall_strip(self.ground, e.lane, s, lat_o, -0.05, 1.2), VEGETATION, inst)
        self.mb.add(
            *surface_strip(self.ground, e.lane, s, lat - 0.4, lat + 0.4, 1.2), VEGETATION, inst
        )
        xy, _ = lane_points(e.lane, s, lat)
        self.occ.mark(xy[:, 0], xy[:, 1])

    def _vehicle(self, x, y, yaw, label) -> None:
        v, t = vehicle_template(label)
        c, s = math.cos(yaw), math.sin(yaw)
        z = float(self.ground.height(x, y))
        world = np.stack(
            [x + c * v[:, 0] - s * v[:, 1], y + s * v[:, 0] + c * v[:, 1], z + v[:, 2]], 1
        )
        inst = self.mb.new_instances(1)
        self.mb.add(world, t, label, inst)
        length, width, _ = VEHICLE_SIZE[label]
        px, py = _rect_points(x, y, length, width, yaw)
        self.occ.mark(px, py)

    def _intersection(self, it) -> None:
        """Corner sidewalks, sidewalks across missing arms, crossings, stop lines, lights."""
        g, mb, sw = self.ground, self.mb, self.layout.sidewalk_width
        cx, cy = it.center
        e = it.ext
        rho = it.corner_radius
        quads = {("E", "N"): (1, 1), ("N", "W"): (-1, 1), ("W", "S"): (-1, -1), ("S", "E"): (1, -1)}
        for (a, b), (sx, sy) in quads.items():
            if a in it.arms and b in it.arms:
                # quarter disk of the curb radius, centred on the box corner
                ox = cx + sx * e["E" if sx > 0 else "W"]
                oy = cy + sy * e["N" if sy > 0 else "S"]
                ang0 = math.atan2(-sy, -sx)
                phi = ang0 + np.linspace(-np.pi / 4, np.pi / 4, 9)
                ax, ay = ox + rho * np.cos(phi), oy + rho * np.sin(phi)
                fan_x = np.concatenate([[ox], ax])
                fan_y = np.concatenate([[oy], ay])
                fz = g.height(fan_x, fan_y) + CURB_HEIGHT
                tri = np.stack([np.zeros(8, int), np.arange(1, 9), np.arange(2, 10)], 1)
                mb.add(np.stack([fan_x, fan_y, fz], 1), tri, SIDEWALK)
                gz = g.height(ax, ay)
                wall = np.stack(
                    [np.stack([ax, ay, gz - 0.02], 1), np.stack([ax, ay, gz + CURB_HEIGHT], 1)], 1
                )
                mb.add(wall.reshape(-1, 3), strip_triangles(1, 9), SIDEWALK)
                px, py = np.meshgrid(np.linspace(0, 1, 8), np.linspace(0, 1, 8))
                self.occ.mark(ox - sx * rho * px, oy - sy * rho * py)
        for d in "ENWS":
            if d in it.arms:
                continue
            # a straight sidewalk across the side with no arm
            if d in "NS":
                sy = 1 if d == "N" else -1
                y0 = cy + sy * e[d]
                x0 = cx - e["W"] - (sw if "W" not in it.arms else 0)
                x1 = cx + e["E"] + (sw if "E" not in it.arms else 0)
                rect = (x0, min(y0, y0 + sy * sw), x1, max(y0, y0 + sy * sw))
                curb = ((x0, y0), (x1, y0))
            else:
                sx = 1 if d == "E" else -1
                x0 = cx + sx * e[d]
                y0 = cy - e["S"] - (sw if "S" not in it.arms else 0)
                y1 = cy + e["N"] + (sw if "N" not in it.arms else 0)
                rect = (min(x0, x0 + sx * sw), y0, max(x0, x0 + sx * sw), y1)
                curb = ((x0, y0), (x0, y1))
            self._patch(*rect, CURB_HEIGHT, SIDEWALK, step=3.0)
            (ax, ay), (bx, by) = curb
            t = np.linspace(0, 1, 12)
            xs, ys = ax + (bx - ax) * t, ay + (by - ay) * t
            gz = g.height(xs, ys)
            wall = np.stack(
                [np.stack([xs, ys, gz - 0.02], 1), np.stack([xs, ys, gz + CURB_HEIGHT], 1)], 1
            )
            mb.add(wall.reshape(-1, 3), strip_triangles(1, 12), SIDEWALK)
            xx, yy = np.meshgrid(
                np.linspace(rect[0], rect[2], 40), np.linspace(rect[1], rect[3], 12)
            )
            self.occ.mark(xx, yy)
        # zebra crossings and stop lines on every arm, traffic lights at junctions
        for d in sorted(it.arms):
            u = np.array([math.cos(DIRS[d]), math.sin(DIRS[d])])
            n = np.array([-u[1], u[0]])
            hw_lanes = it.lanes_hw[d]
            base = it.center + u * (e[d] + 0.8)
            offs = np.arange(-hw_lanes + 0.5, hw_lanes - 0.4, 1.0)
            for o in offs:
                self._quad(base + n * o, u, n, 3.0, 0.5)
            # arriving traffic (heading -u) keeps right, on the +n half of the arm
            stop_c = it.center + u * (e[d] + 4.4) + n * (hw_lanes / 2)
            self._quad(stop_c, u, n, 0.3, hw_lanes - 0.3)
            if it.lights:
                # arriving traffic keeps right: its light stands on the right-hand corner
                h_in = DIRS[OPPOSITE[d]]
                right = np.array([math.cos(h_in - np.pi / 2), math.sin(h_in - np.pi / 2)])
                p = it.center + u * (e[d] + 1.5) + right * (it.hw[d] + 0.7)
                inst = self.poles([p[0]], [p[1]], 5.2, radius=0.12)
                z = float(g.height(p[0], p[1]))
                arm_len = max(2.0, hw_lanes * 0.8)
                arm_c = p - right * arm_len / 2
                yaw = math.atan2(-right[1], -right[0])
                v, t, _ = boxes(arm_c[0], arm_c[1], z + 5.0, z + 5.2, arm_len, 0.15, yaw)
                mb.add(v, t, POLE, inst)
                for q, z_lo in ((p - right * arm_len, z + 4.0), (p, z + 2.6)):
                    v, t, _ = boxes(q[0], q[1], z_lo, z_lo + 1.0, 0.35, 0.35, DIRS[d])
                    mb.add(v, t, TRAFFIC_LIGHT, inst)

    def _quad(self, center, u, n, length, width) -> None:
        c = np.asarray(center)
        pts = np.array(
            [c + u * a * length / 2 + n * b * width / 2 for a in (-1, 1) for b in (-1, 1)]
        )
        z = self.ground.height(pts[:, 0], pts[:, 1]) + MARKING_LIFT
        self.mb.add(np.column_stack([pts, z]), [[0, 1, 3], [0, 3, 2]], ROAD_MARKING)

    def highway(self) -> None:
        """Median barrier or rails with lights, W-beam guard rails on 2 m posts along the
        shoulders, delineator posts every 50 m, marker signs every 100 m, lights along the
        verges where the median has none, sign gantries and overpasses every 0.5-1 km, and the
        verges (`_verge`)."""
        lay = self.layout
        rng = self.rng(2)
        edges = [e for e in lay.edges if e.kind in ("shoulder", "verge")]
        median_lights = bool(rng.random() < 0.7)
        for e in [e for e in lay.edges if e.kind == "median"]:
            if lay.median_wall:
                self.vertical_run(e, 0.0, 0.0, 0.9, WALL, off_road=False)
            else:
                for d in (-0.7, 0.7):  # posts on the median side of each beam
                    post = (0.15, -d / 3.5)
                    self.vertical_run(e, d, 0.5, 0.81, GUARD_RAIL, 2.0, post=post, off_road=False)
            s = self._clip_s(e.lane, e.s0, e.s1)
            if s is not None and median_lights:
                ps = np.arange(s[0] + 10, s[-1], 48.0)
                xy, h = self.edge_points(e, ps, 0.0)
                for side in (1, -1):
                    self.street_lights(xy[:, 0], xy[:, 1], h + side * np.pi / 2, 10.0)
        for e in edges:
            length = e.s1 - e.s0
            if length < 10:
                continue
            rail_d = 0.6 if e.kind == "shoulder" else 0.9
            self.vertical_run(e, rail_d, 0.5, 0.81, GUARD_RAIL, 2.0, post=(0.15, 0.2))
            self._roadside(e, rng, rail_d, lights=not median_lights)
            self._verge(e, rng, start=rail_d + 1.5)
        self._spans(rng)
        self.scatter_trees(1.5, rng, near=110.0)

    def _roadside(self, e: Edge, rng, rail_d: float, lights: bool) -> None:
        """Behind a shoulder's rail: delineator posts (50 m), marker signs (100 m), lights."""
        s = self._clip_s(e.lane, e.s0, e.s1)
        if s is None:
            return
        phase = float(rng.uniform(0, 50))
        xy, _ = self._off_road_points(e, np.arange(s[0] + phase, s[-1], 50.0), rail_d + 0.4)
        self.poles(xy[:, 0], xy[:, 1], 1.0, radius=0.08)
        ps = np.arange(s[0] + phase + 25, s[-1], 100.0)
        xy, h = self._off_road_points(e, ps, rail_d + 0.6)
        self.signs(xy[:, 0], xy[:, 1], h, rng, height=1.3)
        if lights:
            ps = np.arange(s[0] + float(rng.uniform(0, 40)), s[-1], float(rng.uniform(38, 55)))
            xy, h = self._off_road_points(e, ps, rail_d + 1.2)
            self.street_lights(xy[:, 0], xy[:, 1], h - e.side * np.pi / 2, 10.0)

    def _off_road_points(self, e: Edge, s, d):
        """edge_points, less those on a road."""
        xy, h = self.edge_points(e, s, d)
        keep = self.off_road(xy)
        return xy[keep], np.asarray(h)[keep]

    def _spans(self, rng) -> None:
        """Sign gantries (legs beside both carriageways and in the median, a beam with boards
        over the lanes) and overpasses (a deck on abutments and a median pier), one every
        500-1000 m along the median."""
        for e in [e for e in self.layout.edges if e.kind == "median"]:
            s = self._clip_s(e.lane, e.s0, e.s1)
            if s is None:
                continue
            at = float(s[0] + rng.uniform(150, 500))
            while at < s[-1] - 20:
                self._span(e, at, rng)
                at += float(rng.uniform(500, 1000))

    def _span(self, e: Edge, at: float, rng) -> None:
        # median centre to 2 m beyond the rails: half the median, three lanes, the shoulder
        half = e.offset + 2.5 * e.lane.width + 2.5 + 2.0
        (cx, cy), h = self.edge_points(e, at, 0.0)
        across = float(h) + e.side * np.pi / 2  # from the forward carriageway to the other
        ux, uy = math.cos(across), math.sin(across)
        z = float(self.ground.height(cx, cy))
        inst = self.mb.new_instances(1)
        if rng.random() < 0.6:  # a gantry
            d = np.array([-half, 0.0, half])
            v, t, _ = boxes(cx + d * ux, cy + d * uy, z - 0.2, z + 7.6, 0.5, 0.5, h)
            self.mb.add(v, t, POLE, inst)
            v, t, _ = boxes(cx, cy, z + 6.8, z + 7.6, 2 * half + 0.5, 0.6, across)
            self.mb.add(v, t, POLE, inst)
            for side in (-1, 1):
                c = side * half / 2
                v, t, _ = boxes(cx + c * ux, cy + c * uy, z + 5.0, z + 7.4, 0.15, 9.0, h)
                self.mb.add(v, t, TRAFFIC_SIGN, inst)
        else:  # an overpass: abutments beyond both verges, a median pier, the deck
            d = np.array([-half - 2.0, half + 2.0])
            v, t, _ = boxes(cx + d * ux, cy + d * uy, z - 0.5, z + 6.0, 14.0, 1.5, h)
            self.mb.add(v, t, BRIDGE, inst)
            v, t, _ = boxes(cx, cy, z - 0.2, z + 5.6, 3.0, 1.2, h)
            self.mb.add(v, t, BRIDGE, inst)
            v, t, _ = boxes(cx, cy, z + 5.6, z + 6.9, 2 * half + 30.0, 12.0, across)
            self.mb.add(v, t, BRIDGE, inst)
        self.occ.mark(cx + np.array([-half, half]) * ux, cy + np.array([-half, half]) * uy)

    def _verge(self, e: Edge, rng, start: float) -> None:
        """Bushes, trees, a fence or noise wall, signs and the odd building beyond an edge."""
        length = e.s1 - e.s0
        s = np.sort(rng.uniform(e.s0, e.s1, int(length / 4)))
        xy, _ = self.edge_points(e, s, start + rng.uniform(0.5, 6, len(s)))
        self.bushes(xy[:, 0], xy[:, 1], rng)
        s = np.sort(rng.uniform(e.s0, e.s1, int(length / 6)))
        xy, _ = self.edge_points(e, s, start + rng.uniform(6, 30, len(s)))
        self.trees(xy[:, 0], xy[:, 1], rng, scale=float(rng.uniform(1.0, 1.4)))
        if length > 60:
            pieces = np.arange(e.s0, e.s1, 150.0)
            for a in pieces:
                b = min(a + 150.0, e.s1)
                kind = rng.random()
                if kind < 0.25:  # a noise barrier: panels between H-beams every 4 m
                    height = float(rng.uniform(3.0, 4.5))
                    post = (0.25, -0.25)  # the beams stand proud on the road side
                    self.vertical_run(e, start + 1.0, 0.0, height, WALL, 4.0, a, b, post)
                elif kind < 0.75:
                    self.vertical_run(e, start + rng.uniform(8, 16), 0.0, 1.8, FENCE, 3.0, a, b)
        s = np.arange(e.s0 + rng.uniform(20, 120), e.s1 - 5, rng.uniform(150, 300))
        xy, h = self.edge_points(e, s, start + 0.5)
        self.signs(xy[:, 0], xy[:, 1], h, rng, height=3.0)
        s = np.arange(e.s0 + rng.uniform(0, 60), e.s1 - 10, rng.uniform(60, 160))
        for sk in s:
            if rng.random() < 0.5:
                continue
            d = float(rng.uniform(25, 60))
            (cx, cy), yaw = self.edge_points(e, float(sk), d)
            size = rng.uniform(8, 18, 2)
            z0 = float(self.ground.height(cx, cy)) - 0.6
            self.place_box(
                cx, cy, size[0], size[1], float(yaw), z0, z0 + float(rng.uniform(4, 10)), BUILDING
            )

    def open_land(self) -> None:
        """Suburban dressing for highway-env's compact scenarios."""
        rng = self.rng(3)
        for e in self.layout.edges:
            length = e.s1 - e.s0
            if length < 6:
                continue
            s = np.arange(e.s0 + rng.uniform(0, 10), e.s1, rng.uniform(25, 40))
            xy, h = self.edge_points(e, s, 1.2)
            self.street_lights(xy[:, 0], xy[:, 1], h - e.side * np.pi / 2, 7.5)
            self._verge(e, rng, start=2.5)
            if length > 30:
                self.buildings_along(e, float(rng.uniform(12, 25)), rng)
        self.scatter_trees(3.0, rng, near=120.0)

    def verge_edges(self) -> list[Edge]:
        """Road boundaries of a network without dressing hints: lane sides whose outside is
        not road, found on the occupancy raster (which then holds only the roads)."""
        out = []
        for _, lane in self.lanes:
            s = self._clip_s(lane)
            if s is None:
                continue
            for side in (-1, 1):
                probe = side * (lane.width / 2 + 0.9)
                xy, _ = lane_points(lane, s, probe)
                free = ~self.occ.taken(xy[:, 0], xy[:, 1])
                runs = _runs(free)
                for a, b in runs:
                    if s[b - 1] - s[a] > 4:
                        out.append(
                            Edge(lane, float(s[a]), float(s[b - 1]), side, lane.width / 2, "verge")
                        )
        return out

    def build(self) -> Mesh:
        self.roads()
        self.markings()
        if not self.layout.edges and self.layout.style != "town":
            self.layout.edges = self.verge_edges()
        self.road_grid = self.occ.grid.copy()  # the roads alone, before any object
        if self.layout.style == "town":
            self.town()
        elif self.layout.style == "highway":
            self.highway()
        else:
            self.open_land()
        self.terrain()
        return self.mb.build()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where mask is True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _grid_triangles(ny: int, nx: int) -> np.ndarray:
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b = idx[:-1, :-1].reshape(-1), idx[:-1, 1:].reshape(-1)
    c, d = idx[1:, 1:].reshape(-1), idx[1:, :-1].reshape(-1)
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def build_static_world(layout: RoadLayout, ground: Ground, seed: int) -> Mesh:
    """The labelled static mesh of a layout (deterministic for a seed)."""
    return WorldBuilder(layout, ground, seed).build()
