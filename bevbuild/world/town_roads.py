"""The procedural town: a jittered grid of streets (one lane each way) and avenues (two each
way), some streets removed, some bent into S-curves, corners rounded into curves;
intersections with turn lanes of highway-env's `CircularLane`s. Traffic keeps right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork

from .lanes import CL, N, S, bump_lane, fillet, heading_vector, wrap_angle
from .layout import DIRS, EGO_SPEED, OPPOSITE, PI2, URBAN_DASH, Edge, Intersection, RoadLayout

TOWN_LANE_WIDTH = 3.5
PARKING_WIDTH = 2.3
CURB_RADIUS = 7.0  # at street corners
TOWN_SPEED = 13.9  # the lanes' speed limit
MARGIN_M = 110.0  # the world beyond the outer street lines


@dataclass(frozen=True)
class _Grid:
    """The town's street lines: their positions, each line's style (`lanes` each way,
    `parking`, `hw` its half-width), the sidewalk width; and the grid's street segments,
    between nodes (i, j) of the grid."""

    xs: np.ndarray  # x of the vertical lines
    ys: np.ndarray  # y of the horizontal lines
    cols: list[dict]  # the vertical lines' styles
    rows: list[dict]
    sidewalk: float
    edges: frozenset[tuple[tuple[int, int], tuple[int, int]]]

    def point(self, n) -> np.ndarray:
        return np.array([self.xs[n[0]], self.ys[n[1]]])

    def style_of(self, a, b) -> dict:
        return self.rows[a[1]] if a[1] == b[1] else self.cols[a[0]]

    def arms(self) -> dict[tuple, dict[str, tuple]]:
        """node -> {direction: the node that way} along the grid's streets."""
        arms: dict[tuple, dict[str, tuple]] = {}
        for a, b in sorted(self.edges):
            arms.setdefault(a, {})[_direction(a, b)] = b
            arms.setdefault(b, {})[_direction(b, a)] = a
        return arms


@dataclass(frozen=True)
class _Junctions:
    """How each node joins its arms: `kind` ("through", "curve" or "box"), `ext` (how far
    from the node each arm's lanes start, by direction) and the boxes as `Intersection`s."""

    kind: dict[tuple, str]
    ext: dict[tuple, dict[str, float]]
    intersections: list[Intersection]


class _Roads:
    """The town's lanes as they are added: the network, the curb edges, the parking strips
    and the lanes drawn without markings (inside junction boxes)."""

    def __init__(self):
        self.net = RoadNetwork()
        self.edges: list[Edge] = []
        self.strips = []
        self.no_markings: set[LaneIndex] = set()

    def add(self, a_node: str, b_node: str, lanes: list[AbstractLane]) -> list[LaneIndex]:
        ids = []
        for lane in lanes:
            self.net.add_lane(a_node, b_node, lane)
            ids.append((a_node, b_node, len(self.net.graph[a_node][b_node]) - 1))
        return ids


def build_town(seed: int) -> RoadLayout:
    """The town of a seed: its grid, the junctions, the streets between them and the
    connectors through them (one random stream, drawn in that order)."""
    rng = np.random.default_rng([seed, 0x70])
    grid = _grid(rng)
    arms = grid.arms()
    junctions = _junctions(rng, grid, arms)
    roads = _Roads()
    _streets(rng, grid, junctions, roads)
    _connectors(grid, arms, junctions, roads)
    xs, ys = grid.xs, grid.ys
    extent = (xs[0] - MARGIN_M, ys[0] - MARGIN_M, xs[-1] + MARGIN_M, ys[-1] + MARGIN_M)
    return RoadLayout(
        scenario="town",
        style="town",
        seed=seed,
        network=roads.net,
        route=[],
        start_s=0.0,
        ego_speed=EGO_SPEED["town"],
        traffic_speed=(9.5, 13.5),
        traffic_count=14,
        extent=extent,
        dash=URBAN_DASH,
        edges=roads.edges,
        strips=roads.strips,
        intersections=junctions.intersections,
        no_markings=roads.no_markings,
        sidewalk_width=grid.sidewalk,
    )


def _grid(rng: np.random.Generator) -> _Grid:
    """5-6 x 5-6 jittered street lines, one or two of each way avenues, some streets with
    parking; then up to 14 % of the segments removed, every node keeping two arms and the
    grid staying connected."""
    w, park_w = TOWN_LANE_WIDTH, PARKING_WIDTH
    nx, ny = (int(v) for v in rng.integers(5, 7, size=2))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(78, 118, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(78, 118, ny - 1))])
    xs -= xs.mean()
    ys -= ys.mean()
    sidewalk = float(rng.uniform(3.0, 4.0))

    def line_style(count: int) -> list[dict]:
        styles = []
        avenues = rng.choice(count, size=min(1 + int(rng.integers(0, 2)), count - 2), replace=False)
        for i in range(count):
            lanes = 2 if i in avenues else 1
            parking = (lanes == 1) and rng.random() < 0.6
            styles.append({"lanes": lanes, "parking": parking, "hw": lanes * w + park_w * parking})
        return styles

    cols, rows = line_style(nx), line_style(ny)
    edges = {((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)}
    edges |= {((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)}
    order = sorted(edges)
    for k in rng.permutation(len(order))[: int(0.14 * len(order))]:
        e = order[k]
        trial = edges - {e}
        if _degrees_ok(trial, nx, ny) and _connected(trial, nx, ny):
            edges = trial
    return _Grid(xs, ys, cols, rows, sidewalk, frozenset(edges))


def _junctions(rng: np.random.Generator, grid: _Grid, arms: dict) -> _Junctions:
    """Each node: a straight join, a curve (most corners of two equal streets without
    parking) or a box whose arms start past the crossing road's curb and the corner radius."""
    w, rho = TOWN_LANE_WIDTH, CURB_RADIUS
    kind, ext, inters = {}, {}, []
    for n, arm in sorted(arms.items()):
        dirs = frozenset(arm)
        row, col = grid.rows[n[1]], grid.cols[n[0]]
        hw = {"E": row["hw"], "W": row["hw"], "N": col["hw"], "S": col["hw"]}
        lanes_hw = {d: (row if d in "EW" else col)["lanes"] * w for d in "ENWS"}
        if len(dirs) == 2 and dirs in ({"E", "W"}, {"N", "S"}):
            kind[n] = "through"
            ext[n] = dict.fromkeys(dirs, 1.5)
        elif len(dirs) == 2 and row == col and not row["parking"] and rng.random() < 0.8:
            kind[n] = "curve"
            ext[n] = dict.fromkeys(dirs, float(rng.uniform(18, 28)))
        else:
            kind[n] = "box"
            # an arm's lanes start past the crossing road's curb and the corner radius; a
            # side without an arm ends at the curb of the road along it
            e = {}
            for d in "ENWS":
                across = col["hw"] if d in "EW" else row["hw"]
                e[d] = across + rho if d in dirs else (row["hw"] if d in "NS" else col["hw"])
            ext[n] = e
            inters.append(
                Intersection(
                    center=grid.point(n),
                    ext=e,
                    arms=dirs,
                    hw=hw,
                    lanes_hw=lanes_hw,
                    corner_radius=rho,
                    lights=len(dirs) >= 3,
                )
            )
    return _Junctions(kind, ext, inters)


def _streets(rng: np.random.Generator, grid: _Grid, junctions: _Junctions, roads: _Roads) -> None:
    """Each street's lanes, each way, from the junction at one end to the one at the other;
    a third of the long streets bent in a smooth S."""
    w, park_w, ext = TOWN_LANE_WIDTH, PARKING_WIDTH, junctions.ext
    for a, b in sorted(grid.edges):
        d = _direction(a, b)
        st = grid.style_of(a, b)
        u = heading_vector(DIRS[d])
        start, end = grid.point(a) + u * ext[a][d], grid.point(b) - u * ext[b][OPPOSITE[d]]
        length = float(np.linalg.norm(end - start))
        amp = 0.0
        if st["lanes"] == 1 and length > 60 and rng.random() < 0.35:
            amp = float(rng.uniform(2.5, 5.0) * rng.choice([-1, 1]))
        for p0, p1, sign, src, dst in ((start, end, 1, a, b), (end, start, -1, b, a)):
            k_lanes = st["lanes"]
            lanes = []
            for k in range(k_lanes):
                types = _street_lines(k, k_lanes, sign == 1, st)
                lanes.append(bump_lane(p0, p1, -(k + 0.5) * w, sign * amp, w, types, TOWN_SPEED))
            roads.add(f"{_node(src)}>{_node(dst)}", f"{_node(dst)}<{_node(src)}", lanes)
            outer_lane = lanes[-1]
            edge_off = w / 2 + park_w * st["parking"]
            if st["parking"]:
                roads.strips.append((outer_lane, 0.0, outer_lane.length, -w / 2 - park_w, -w / 2))
            roads.edges.append(Edge(outer_lane, 0.0, outer_lane.length, -1, edge_off, "curb"))


def _connectors(grid: _Grid, arms: dict, junctions: _Junctions, roads: _Roads) -> None:
    """Inside each node, a chain of lanes from every arriving street to every leaving one:
    straight on and through curves lane by lane, a turn in a box from the lane on its side."""
    w, park_w = TOWN_LANE_WIDTH, PARKING_WIDTH
    kind, ext = junctions.kind, junctions.ext
    for n, arm in sorted(arms.items()):
        c = grid.point(n)
        for d_in, src in sorted(arm.items()):
            for d_out, dst in sorted(arm.items()):
                if d_in == d_out:
                    continue
                st_in, st_out = grid.style_of(n, src), grid.style_of(n, dst)
                h_in = DIRS[OPPOSITE[d_in]]  # arriving from the d_in side, heading inwards
                h_out = DIRS[d_out]
                a_node, b_node = f"{_node(n)}<{_node(src)}", f"{_node(n)}>{_node(dst)}"
                straight = abs(wrap_angle(h_out - h_in)) < 0.1
                if straight or kind[n] == "curve":
                    pairs = [(k, k) for k in range(min(st_in["lanes"], st_out["lanes"]))]
                else:
                    left_turn = wrap_angle(h_out - h_in) > 0
                    k_in = 0 if left_turn else st_in["lanes"] - 1
                    k_out = 0 if left_turn else st_out["lanes"] - 1
                    pairs = [(k_in, k_out)]
                chains = []
                for k_in, k_out in pairs:
                    p = (
                        c
                        + heading_vector(DIRS[d_in]) * ext[n][d_in]
                        + heading_vector(h_in - PI2) * (k_in + 0.5) * w
                    )
                    q = (
                        c
                        + heading_vector(DIRS[d_out]) * ext[n][d_out]
                        + heading_vector(h_out - PI2) * (k_out + 0.5) * w
                    )
                    if kind[n] == "box":
                        types = [N, N]
                    else:  # curves and straight joins carry the street's lines on
                        types = _street_lines(k_in, len(pairs), d_in < d_out, st_in)
                    chains.append(fillet(p, h_in, q, h_out, w, types, TOWN_SPEED))
                pieces = len(chains[0])
                nodes = [a_node] + [f"{a_node}~{d_out}{i}" for i in range(1, pieces)] + [b_node]
                for i in range(pieces):
                    ids = roads.add(nodes[i], nodes[i + 1], [ch[i] for ch in chains])
                    if kind[n] == "box":
                        roads.no_markings.update(ids)
                        continue
                    outer = chains[-1][i]
                    parking = park_w * (kind[n] == "through" and st_in["parking"])
                    if parking:
                        roads.strips.append((outer, 0.0, outer.length, -w / 2 - park_w, -w / 2))
                    roads.edges.append(Edge(outer, 0.0, outer.length, -1, w / 2 + parking, "curb"))


def _node(n) -> str:
    return f"{n[0]}{n[1]}"


def _direction(a, b) -> str:
    return {(1, 0): "E", (-1, 0): "W", (0, 1): "N", (0, -1): "S"}[(b[0] - a[0], b[1] - a[1])]


def _street_lines(k: int, k_lanes: int, draws_centre: bool, style: dict) -> list[int]:
    """Line types [right, left] of lane k (0 = next to the centre line) of a town street.

    The centre line belongs to one direction only, so its dashes are drawn once: dashed on
    streets, solid on avenues; lane dividers dashed; an edge line where a parking strip or an
    avenue's kerb lane needs one.
    """
    left = (S if k_lanes == 1 else CL) if k == 0 and draws_centre else N
    outer = k == k_lanes - 1
    right = S if not outer else (CL if (style["parking"] or k_lanes > 1) else N)
    return [right, left]


def _degrees_ok(edges, nx, ny) -> bool:
    deg: dict = {}
    for a, b in edges:
        deg[a] = deg.get(a, 0) + 1
        deg[b] = deg.get(b, 0) + 1
    return len(deg) == nx * ny and min(deg.values()) >= 2


def _connected(edges, nx, ny) -> bool:
    adj: dict = {}
    for a, b in edges:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    seen, stack = {(0, 0)}, [(0, 0)]
    while stack:
        for m in adj.get(stack.pop(), []):
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == nx * ny
