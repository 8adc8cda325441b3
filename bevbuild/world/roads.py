"""Road networks on highway-env: its own scenarios, a procedural town and a procedural highway.

Every scenario becomes a `RoadLayout`: a highway-env `RoadNetwork` (so highway-env's
vehicles drive on it), the ego's route through it, and the hints the 3D world needs to dress
the roads (which lane edges carry curbs and sidewalks, shoulders or guard rails; where the
intersections are). Lateral coordinates follow highway-env: positive is to the left of the
lane direction in the world's x-y plane (z up). Town and highway traffic keeps right.

- `town`: a jittered grid of streets (one lane each way) and avenues (two each way), some
  streets removed, some bent into S-curves, corners rounded into curves; intersections with
  turn lanes of highway-env's `CircularLane`s.
- `highway`: two carriageways of three lanes built from highway-env `StraightLane`s and
  `CircularLane`s, with gentle curves, a paved median and hard shoulders.
- `merge`, `intersection`, `roundabout`, `racetrack`, `exit`: the road networks of
  highway-env's environments of those names, unchanged; where the ego's route reaches a
  dead end, the road continues straight on (an extension lane) so any number of frames
  can be driven.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from ..recipe import SCENARIOS

URBAN_DASH = (3.0, 5.0)  # dashed line: 3 m stripe, 5 m gap (urban practice)
HIGHWAY_DASH = (6.0, 12.0)  # 6 m stripe, 12 m gap (motorway practice)
TOWN_LANE_WIDTH = 3.5
HIGHWAY_LANE_WIDTH = 3.75

N, S, C, CL = LineType.NONE, LineType.STRIPED, LineType.CONTINUOUS, LineType.CONTINUOUS_LINE


# ---- vectorised lane geometry ---------------------------------------------------------------


def lane_points(lane: AbstractLane, s, lateral=0.0) -> tuple[np.ndarray, np.ndarray]:
    """World (…, 2) positions and headings of lane coordinates (s, lateral), vectorised."""
    s, lat = np.broadcast_arrays(
        np.asarray(s, dtype=np.float64), np.asarray(lateral, dtype=np.float64)
    )
    if isinstance(lane, SineLane):
        off = lat + lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        xy = lane.start + s[..., None] * lane.direction + off[..., None] * lane.direction_lateral
        slope = lane.amplitude * lane.pulsation * np.cos(lane.pulsation * s + lane.phase)
        return xy, lane.heading + np.arctan(slope)
    if isinstance(lane, StraightLane):
        xy = lane.start + s[..., None] * lane.direction + lat[..., None] * lane.direction_lateral
        return xy, np.full(s.shape, lane.heading)
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        r = lane.radius - lat * lane.direction
        xy = lane.center + r[..., None] * np.stack([np.cos(phi), np.sin(phi)], -1)
        return xy, phi + lane.direction * np.pi / 2
    flat_s, flat_l = s.reshape(-1), lat.reshape(-1)
    xy = np.array([lane.position(a, b) for a, b in zip(flat_s, flat_l, strict=True)])
    hd = np.array([lane.heading_at(a) for a in flat_s])
    return xy.reshape(*s.shape, 2), hd.reshape(s.shape)


def lane_radius(lane: AbstractLane) -> float:
    """Smallest radius of curvature of a lane (inf for straight lanes)."""
    if isinstance(lane, SineLane):
        k = abs(lane.amplitude) * lane.pulsation**2
        return 1 / k if k > 0 else math.inf
    if isinstance(lane, CircularLane):
        return float(lane.radius)
    if isinstance(lane, StraightLane):
        return math.inf
    s = np.linspace(0, lane.length, max(3, int(lane.length / 2)))
    h = np.unwrap([lane.heading_at(v) for v in s])
    k = np.abs(np.diff(h)) / np.maximum(np.diff(s), 1e-6)
    return float(1 / k.max()) if k.max() > 0 else math.inf


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def arc_lane(center, radius, phase0, phase1, width, line_types, speed) -> CircularLane:
    """A circular lane from phase0 to phase1 (counter-clockwise when phase1 > phase0)."""
    ccw = phase1 > phase0  # highway-env's `clockwise` is counter-clockwise in a y-up frame
    return CircularLane(
        center,
        radius,
        phase0,
        phase1,
        clockwise=ccw,
        width=width,
        line_types=line_types,
        speed_limit=speed,
    )


def fillet(p, heading_in, q, heading_out, width, line_types, speed) -> list[AbstractLane]:
    """Lanes from p (arriving with heading_in) to q (leaving with heading_out): straight,
    or a circular arc tangent to both directions with straight run-ins where needed."""
    d_in, d_out = _unit(heading_in), _unit(heading_out)
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    theta = abs(float(_wrap(heading_out - heading_in)))
    if theta < math.radians(5):
        return [StraightLane(p, q, width=width, line_types=line_types, speed_limit=speed)]
    # corner k = p + t1 d_in = q - t2 d_out
    a = np.stack([d_in, d_out], 1)
    t1, t2 = np.linalg.solve(a, q - p)
    t = min(t1, t2)
    radius = t / math.tan(theta / 2)
    corner = p + t1 * d_in
    p1, q1 = corner - t * d_in, corner + t * d_out
    normal = np.array([-d_in[1], d_in[0]]) * (1 if cross > 0 else -1)
    center = p1 + radius * normal
    ph0 = math.atan2(*(p1 - center)[::-1])
    ph1 = ph0 + theta * (1 if cross > 0 else -1)
    lanes: list[AbstractLane] = []
    if t1 - t > 0.05:
        lanes.append(StraightLane(p, p1, width=width, line_types=line_types, speed_limit=speed))
    lanes.append(arc_lane(center, radius, ph0, ph1, width, line_types, speed))
    if t2 - t > 0.05:
        lanes.append(StraightLane(q1, q, width=width, line_types=line_types, speed_limit=speed))
    return lanes


def bump_lane(start, end, lateral, amplitude, width, line_types, speed) -> AbstractLane:
    """A lane offset `lateral` from the chord start->end whose centre line bulges sideways by
    `amplitude` at mid-length: offset(s) = lateral + amplitude (1 - cos(2 pi s / L)) / 2, with
    zero slope at both ends, so it joins straight intersection arms smoothly."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    d = (end - start) / np.linalg.norm(end - start)
    n = np.array([-d[1], d[0]])
    shift = (lateral + amplitude / 2) * n
    if amplitude == 0:
        return StraightLane(
            start + lateral * n, end + lateral * n, width, line_types, speed_limit=speed
        )
    length = float(np.linalg.norm(end - start))
    return SineLane(
        start + shift,
        end + shift,
        amplitude / 2,
        2 * np.pi / length,
        -np.pi / 2,
        width=width,
        line_types=line_types,
        speed_limit=speed,
    )


# ---- the layout -----------------------------------------------------------------------------


@dataclass
class Edge:
    """A road boundary along one side of a lane: lateral = side * (offset + d) for d >= 0
    outward from the boundary; the road surface ends at `offset` from the lane centre."""

    lane: AbstractLane
    s0: float
    s1: float
    side: int  # -1 right of the lane direction, +1 left
    offset: float
    kind: str  # "curb" (town sidewalk), "shoulder" (highway verge), "median", "verge"


@dataclass
class Intersection:
    center: np.ndarray  # (2,)
    ext: dict[str, float]  # half-size of the road box towards E, N, W, S
    arms: frozenset[str]
    hw: dict[str, float]  # road half-width (lanes and parking) towards each direction
    lanes_hw: dict[str, float]  # half-width of the driving lanes towards each direction
    corner_radius: float
    lights: bool


@dataclass
class RoadLayout:
    scenario: str
    style: str  # town | highway | open
    seed: int
    network: RoadNetwork
    route: list[LaneIndex]
    start_s: float  # the ego's start on route[0]
    ego_speed: float
    traffic_speed: tuple[float, float]
    traffic_count: int  # vehicles kept around the ego
    extent: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the world
    dash: tuple[float, float]
    edges: list[Edge] = field(default_factory=list)
    strips: list[tuple[AbstractLane, float, float, float, float]] = field(default_factory=list)
    intersections: list[Intersection] = field(default_factory=list)
    no_markings: set[LaneIndex] = field(default_factory=set)
    sidewalk_width: float = 0.0
    median_wall: bool = False

    def lanes(self) -> list[tuple[LaneIndex, AbstractLane]]:
        return [
            ((a, b, i), lane)
            for a, tos in self.network.graph.items()
            for b, lanes in tos.items()
            for i, lane in enumerate(lanes)
        ]


PI2 = math.pi / 2
DIRS = {"E": 0.0, "N": math.pi / 2, "W": math.pi, "S": -math.pi / 2}
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}


# ---- the procedural town --------------------------------------------------------------------


def build_town(seed: int) -> RoadLayout:
    rng = np.random.default_rng([seed, 0x70])
    w = TOWN_LANE_WIDTH
    park_w = 2.3
    nx, ny = (int(v) for v in rng.integers(5, 7, size=2))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(78, 118, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(78, 118, ny - 1))])
    xs -= xs.mean()
    ys -= ys.mean()
    sidewalk = float(rng.uniform(3.0, 4.0))
    rho = 7.0  # curb radius at street corners

    def line_style(count: int) -> list[dict]:
        styles = []
        avenues = rng.choice(count, size=min(1 + int(rng.integers(0, 2)), count - 2), replace=False)
        for i in range(count):
            lanes = 2 if i in avenues else 1
            parking = (lanes == 1) and rng.random() < 0.6
            styles.append({"lanes": lanes, "parking": parking, "hw": lanes * w + park_w * parking})
        return styles

    cols, rows = line_style(nx), line_style(ny)  # cols: vertical lines x = xs[i]
    # edges of the grid graph; drop some interior ones, keeping every node at degree >= 2
    # and the graph connected
    edges = {((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)}
    edges |= {((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)}
    order = sorted(edges)
    for k in rng.permutation(len(order))[: int(0.14 * len(order))]:
        e = order[k]
        trial = edges - {e}
        if _degrees_ok(trial, nx, ny) and _connected(trial, nx, ny):
            edges = trial

    def node_name(n) -> str:
        return f"{n[0]}{n[1]}"

    def direction(a, b) -> str:
        return {(1, 0): "E", (-1, 0): "W", (0, 1): "N", (0, -1): "S"}[(b[0] - a[0], b[1] - a[1])]

    def style_of(a, b) -> dict:
        return rows[a[1]] if a[1] == b[1] else cols[a[0]]

    arms: dict[tuple, dict[str, tuple]] = {}
    for a, b in sorted(edges):
        arms.setdefault(a, {})[direction(a, b)] = b
        arms.setdefault(b, {})[direction(b, a)] = a

    kind, ext, inters = {}, {}, []
    for n, arm in sorted(arms.items()):
        dirs = frozenset(arm)
        row, col = rows[n[1]], cols[n[0]]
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
                    center=np.array([xs[n[0]], ys[n[1]]]),
                    ext=e,
                    arms=dirs,
                    hw=hw,
                    lanes_hw=lanes_hw,
                    corner_radius=rho,
                    lights=len(dirs) >= 3,
                )
            )

    net = RoadNetwork()
    edges_out: list[Edge] = []
    strips = []
    no_markings: set[LaneIndex] = set()
    speed = 13.9

    def add(a_node: str, b_node: str, lanes: list[AbstractLane]) -> list[LaneIndex]:
        ids = []
        for lane in lanes:
            net.add_lane(a_node, b_node, lane)
            ids.append((a_node, b_node, len(net.graph[a_node][b_node]) - 1))
        return ids

    # streets: lanes from the box edge at a to the box edge at b, each way
    for a, b in sorted(edges):
        d = direction(a, b)
        st = style_of(a, b)
        pa = np.array([xs[a[0]], ys[a[1]]])
        pb = np.array([xs[b[0]], ys[b[1]]])
        u = _unit(DIRS[d])
        start, end = pa + u * ext[a][d], pb - u * ext[b][OPPOSITE[d]]
        length = float(np.linalg.norm(end - start))
        amp = 0.0
        if st["lanes"] == 1 and length > 60 and rng.random() < 0.35:
            amp = float(rng.uniform(2.5, 5.0) * rng.choice([-1, 1]))
        for p0, p1, sign, src, dst in ((start, end, 1, a, b), (end, start, -1, b, a)):
            k_lanes = st["lanes"]
            lanes = []
            for k in range(k_lanes):
                types = _street_lines(k, k_lanes, sign == 1, st)
                lanes.append(bump_lane(p0, p1, -(k + 0.5) * w, sign * amp, w, types, speed))
            add(f"{node_name(src)}>{node_name(dst)}", f"{node_name(dst)}<{node_name(src)}", lanes)
            outer_lane = lanes[-1]
            edge_off = w / 2 + park_w * st["parking"]
            if st["parking"]:
                strips.append((outer_lane, 0.0, outer_lane.length, -w / 2 - park_w, -w / 2))
            edges_out.append(Edge(outer_lane, 0.0, outer_lane.length, -1, edge_off, "curb"))

    # connectors inside each node, from every arriving street to every leaving one
    for n, arm in sorted(arms.items()):
        c = np.array([xs[n[0]], ys[n[1]]])
        for d_in, src in sorted(arm.items()):
            for d_out, dst in sorted(arm.items()):
                if d_in == d_out:
                    continue
                st_in, st_out = style_of(n, src), style_of(n, dst)
                h_in = DIRS[OPPOSITE[d_in]]  # arriving from the d_in side, heading inwards
                h_out = DIRS[d_out]
                a_node, b_node = (
                    f"{node_name(n)}<{node_name(src)}",
                    f"{node_name(n)}>{node_name(dst)}",
                )
                straight = abs(_wrap(h_out - h_in)) < 0.1
                if straight or kind[n] == "curve":
                    pairs = [(k, k) for k in range(min(st_in["lanes"], st_out["lanes"]))]
                else:
                    left_turn = _wrap(h_out - h_in) > 0
                    k_in = 0 if left_turn else st_in["lanes"] - 1
                    k_out = 0 if left_turn else st_out["lanes"] - 1
                    pairs = [(k_in, k_out)]
                chains = []
                for k_in, k_out in pairs:
                    p = c + _unit(DIRS[d_in]) * ext[n][d_in] + _unit(h_in - PI2) * (k_in + 0.5) * w
                    q = (
                        c
                        + _unit(DIRS[d_out]) * ext[n][d_out]
                        + _unit(h_out - PI2) * (k_out + 0.5) * w
                    )
                    if kind[n] == "box":
                        types = [N, N]
                    else:  # curves and straight joins carry the street's lines on
                        types = _street_lines(k_in, len(pairs), d_in < d_out, st_in)
                    chains.append(fillet(p, h_in, q, h_out, w, types, speed))
                pieces = len(chains[0])
                nodes = [a_node] + [f"{a_node}~{d_out}{i}" for i in range(1, pieces)] + [b_node]
                for i in range(pieces):
                    ids = add(nodes[i], nodes[i + 1], [ch[i] for ch in chains])
                    if kind[n] == "box":
                        no_markings.update(ids)
                        continue
                    outer = chains[-1][i]
                    parking = park_w * (kind[n] == "through" and st_in["parking"])
                    if parking:
                        strips.append((outer, 0.0, outer.length, -w / 2 - park_w, -w / 2))
                    edges_out.append(Edge(outer, 0.0, outer.length, -1, w / 2 + parking, "curb"))

    margin = 110.0
    extent = (xs[0] - margin, ys[0] - margin, xs[-1] + margin, ys[-1] + margin)
    layout = RoadLayout(
        scenario="town",
        style="town",
        seed=seed,
        network=net,
        route=[],
        start_s=0.0,
        ego_speed=EGO_SPEED["town"],
        traffic_speed=(9.5, 13.5),
        traffic_count=14,
        extent=extent,
        dash=URBAN_DASH,
        edges=edges_out,
        strips=strips,
        intersections=inters,
        no_markings=no_markings,
        sidewalk_width=sidewalk,
    )
    return layout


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


# ---- the procedural highway -----------------------------------------------------------------


def build_highway(seed: int, length_m: float) -> RoadLayout:
    rng = np.random.default_rng([seed, 0x68])
    w = HIGHWAY_LANE_WIDTH
    k_lanes = 3
    median = 3.0  # paved, between the inner edge lines
    shoulder = 2.5
    speed = 30.0
    # centre line: straight lead-in, then alternating arcs and straights
    segments: list[tuple] = [("straight", 250.0)]
    total = 250.0
    while total < length_m + 250:
        radius = float(rng.uniform(450, 1000))
        angle = float(rng.uniform(12, 35)) * float(rng.choice([-1, 1]))
        segments.append(("arc", radius, math.radians(angle)))
        total += radius * math.radians(abs(angle))
        straight = float(rng.uniform(120, 380))
        segments.append(("straight", straight))
        total += straight
    net = RoadNetwork()
    edges: list[Edge] = []
    strips = []
    pos, heading = np.zeros(2), 0.0
    offsets = [median / 2 + (k + 0.5) * w for k in range(k_lanes)]  # right of travel
    forward_nodes = [f"f{i}" for i in range(len(segments) + 1)]
    reverse_nodes = [f"r{i}" for i in range(len(segments) + 1)]
    for i, seg in enumerate(segments):
        d = _unit(heading)
        left = np.array([-d[1], d[0]])
        fwd, rev = [], []
        if seg[0] == "straight":
            end = pos + d * seg[1]
            new_heading = heading
            for o in offsets:
                fwd.append(StraightLane(pos - left * o, end - left * o, w, speed_limit=speed))
                rev.append(StraightLane(end + left * o, pos + left * o, w, speed_limit=speed))
        else:
            radius, angle = seg[1], seg[2]
            sign = 1 if angle > 0 else -1
            center = pos + left * radius * sign
            ph0 = math.atan2(*(pos - center)[::-1])
            ph1 = ph0 + angle
            for o in offsets:
                r_f = radius + o * sign  # the forward lanes lie right of the centre line
                r_r = radius - o * sign
                fwd.append(arc_lane(center, r_f, ph0, ph1, w, None, speed))
                rev.append(arc_lane(center, r_r, ph1, ph0, w, None, speed))
            end = center + radius * _unit(ph1)
            new_heading = heading + angle
        for lanes in (fwd, rev):
            for k, lane in enumerate(lanes):
                inner, outer = k == 0, k == k_lanes - 1
                lane.line_types = [CL if outer else S, CL if inner else N]
        for lane in fwd:
            net.add_lane(forward_nodes[i], forward_nodes[i + 1], lane)
        for lane in rev:
            net.add_lane(reverse_nodes[i + 1], reverse_nodes[i], lane)
        for lanes in (fwd, rev):
            outer_lane, inner_lane = lanes[-1], lanes[0]
            strips.append((outer_lane, 0.0, outer_lane.length, -w / 2 - shoulder, -w / 2))
            strips.append((inner_lane, 0.0, inner_lane.length, w / 2, w / 2 + median / 2 + 0.05))
            edges.append(Edge(outer_lane, 0.0, outer_lane.length, -1, w / 2 + shoulder, "shoulder"))
        edges.append(Edge(fwd[0], 0.0, fwd[0].length, 1, w / 2 + median / 2, "median"))
        pos, heading = end, new_heading
    pts = np.concatenate(
        [lane_points(lane, np.linspace(0, lane.length, 20))[0] for _, lane in _lanes(net)]
    )
    margin = 130.0
    extent = (*(pts.min(0) - margin), *(pts.max(0) + margin))
    route = [(forward_nodes[i], forward_nodes[i + 1], None) for i in range(len(segments))]
    return RoadLayout(
        scenario="highway",
        style="highway",
        seed=seed,
        network=net,
        route=route,
        start_s=140.0,
        ego_speed=EGO_SPEED["highway"],
        traffic_speed=(21.0, 29.0),
        traffic_count=22,
        extent=extent,
        dash=HIGHWAY_DASH,
        edges=edges,
        strips=strips,
        median_wall=bool(rng.random() < 0.35),
    )


def _lanes(net: RoadNetwork):
    for a, tos in net.graph.items():
        for b, lanes in tos.items():
            for i, lane in enumerate(lanes):
                yield (a, b, i), lane


# ---- highway-env's own scenarios ------------------------------------------------------------


def env_network(scenario: str) -> RoadNetwork:
    """The road network of a highway-env environment (`merge`, `intersection`, …)."""
    from highway_env.envs.exit_env import ExitEnv
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.racetrack_env import RacetrackEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    cls = {
        "merge": MergeEnv,
        "intersection": IntersectionEnv,
        "roundabout": RoundaboutEnv,
        "racetrack": RacetrackEnv,
        "exit": ExitEnv,
    }[scenario]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = cls.__new__(cls)
        env.config = env.default_config()
        env.np_random = np.random.default_rng(0)
        env.road = None
        make = getattr(env, "_make_road", None) or env._create_road
        make()
    return env.road.network


ENV_SPEEDS = {
    "merge": (22.0, (18.0, 26.0), "highway"),
    "exit": (22.0, (18.0, 26.0), "highway"),
    "intersection": (10.0, (7.0, 10.0), "open"),
    "roundabout": (12.0, (9.0, 13.0), "open"),
    "racetrack": (10.0, (7.0, 10.0), "open"),
}


def _sweep(ph0: float, ph1: float, ccw: bool) -> float:
    """The end phase reached from ph0 turning towards ph1 the given way round."""
    return ph0 + (ph1 - ph0) % (2 * np.pi) if ccw else ph0 - (ph0 - ph1) % (2 * np.pi)


def balloon_loop(a_end, heading, b_start, width, speed, r1=10.0, r2=15.0) -> list[CircularLane]:
    """A turn-around from a lane ending at a_end (heading `heading`) into a lane that starts
    at b_start beside it the opposite way: an arc away from b, a wide arc the other way round
    past the far side, and an arc back into b (a balloon loop)."""
    d = _unit(heading)
    left = np.array([-d[1], d[0]])
    offset = float(np.dot(b_start - a_end, left))
    n = left * (1.0 if offset > 0 else -1.0)  # towards b
    ccw_b = offset < 0  # the first and last arcs turn away from b
    delta = abs(offset)
    c = math.sqrt(max((r1 + r2) ** 2 - (delta / 2 + r1) ** 2, 1.0))
    c1, c3 = a_end - n * r1, b_start + n * r1
    c2 = (a_end + b_start) / 2 + d * c

    def phase(p, centre) -> float:
        return math.atan2(p[1] - centre[1], p[0] - centre[0])

    ph_a = phase(a_end, c1)
    ph_t1 = _sweep(ph_a, phase(c2, c1), ccw_b)
    ph2_0 = phase(c1, c2)
    ph2_1 = _sweep(ph2_0, phase(c3, c2), not ccw_b)
    ph3_0 = phase(c2, c3)
    ph_b = _sweep(ph3_0, phase(b_start, c3), ccw_b)
    lines = [N, N]
    return [
        arc_lane(c1, r1, ph_a, ph_t1, width, lines, speed),
        arc_lane(c2, r2, ph2_0, ph2_1, width, lines, speed),
        arc_lane(c3, r1, ph3_0, ph_b, width, lines, speed),
    ]


def add_turnarounds(net: RoadNetwork) -> None:
    """Close dead ends that have a lane back into the network beside them with a balloon loop,
    so a drive through highway-env's compact scenarios can go on for ever."""
    starts = []
    for c, tos in net.graph.items():
        for lanes in tos.values():
            p, h = lane_points(lanes[0], 0.0)
            starts.append((c, p, float(h)))
    for a, b in sorted((a, b) for a, tos in net.graph.items() for b in tos):
        if successors(net, (a, b)):
            continue
        lane = net.graph[a][b][-1]
        end, h = lane_points(lane, lane.length)
        for c, p, hc in starts:
            left = np.array([-math.sin(h), math.cos(h)])
            off = float(np.dot(p - end, left))
            along = float(np.dot(p - end, _unit(float(h))))
            if 2.0 < abs(off) < 12.0 and abs(along) < 3.0 and abs(_wrap(hc - h - np.pi)) < 0.3:
                loop = balloon_loop(end, float(h), p, lane.width, lane.speed_limit or 10.0)
                nodes = [b, f"{b}~loop1", f"{b}~loop2", c]
                for i, piece in enumerate(loop):
                    net.add_lane(nodes[i], nodes[i + 1], piece)
                break


def build_env_scenario(scenario: str, seed: int) -> RoadLayout:
    net = env_network(scenario)
    add_turnarounds(net)
    ego_speed, traffic_speed, style = ENV_SPEEDS[scenario]
    return RoadLayout(
        scenario=scenario,
        style=style,
        seed=seed,
        network=net,
        route=[],
        start_s=5.0,
        ego_speed=ego_speed,
        traffic_speed=traffic_speed,
        traffic_count=10,
        extent=(0, 0, 0, 0),
        dash=HIGHWAY_DASH if style == "highway" else URBAN_DASH,
    )


# ---- routes ---------------------------------------------------------------------------------


def successors(net: RoadNetwork, index: tuple[str, str]) -> list[str]:
    """Roads that continue road `index` without reversing (no U-turns at dead ends)."""
    a, b = index
    lane = net.graph[a][b][0]
    end, heading = lane_points(lane, lane.length)
    out = []
    for c, lanes in net.graph.get(b, {}).items():
        start, h2 = lane_points(lanes[0], 0.0)
        gap = min(
            float(
                np.linalg.norm(lane_points(lane, lane.length, 0.0)[0] - lane_points(other, 0.0)[0])
            )
            for other in lanes
        )
        if abs(float(_wrap(h2 - heading))) < math.radians(100) and gap < 6.0:
            out.append(c)
    return out


def _turn(net: RoadNetwork, a: str, b: str, c: str) -> float:
    """Heading change from road (a, b) into road (b, c), following one-way chains."""
    h0 = lane_points(net.graph[a][b][0], net.graph[a][b][0].length)[1]
    prev, cur = b, c
    for _ in range(4):
        lane = net.graph[prev][cur][0]
        h1 = lane_points(lane, lane.length)[1]
        nxt = net.graph.get(cur, {})
        if len(nxt) != 1:
            break
        prev, cur = cur, next(iter(nxt))
    return float(_wrap(h1 - h0))


def plan_route(
    layout: RoadLayout, distance_m: float, rng: np.random.Generator, straight_weight: float = 1.0
) -> None:
    """Extend layout.route (or start one) with a random drive of at least `distance_m` beyond
    the start, never reversing; a dead end gets a straight extension lane."""
    net = layout.network
    route = list(layout.route)
    if not route:
        roads = sorted((a, b) for a, tos in net.graph.items() for b in tos if "~" not in b)
        long = [r for r in roads if net.graph[r[0]][r[1]][0].length > 40] or roads
        pool = [r for r in long if len(successors(net, r)) > 1] or long
        a, b = pool[int(rng.integers(len(pool)))]
        route = [(a, b, None)]
    length = -layout.start_s + sum(net.graph[a][b][0].length for a, b, _ in route)
    while length < distance_m:
        a, b, _ = route[-1]
        nxt = successors(net, (a, b))
        if not nxt:
            ext = f"{b}~ext"
            extra = distance_m - length + 150.0
            for lane in net.graph[a][b]:
                end, h = lane_points(lane, lane.length)
                net.add_lane(
                    b,
                    ext,
                    StraightLane(
                        end,
                        end + _unit(float(h)) * extra,
                        lane.width,
                        lane.line_types,
                        speed_limit=lane.speed_limit,
                    ),
                )
            route.append((b, ext, None))
            length += extra
            break
        weights = np.array(
            [1.0 if abs(_turn(net, a, b, c)) > math.radians(30) else straight_weight for c in nxt]
        )
        c = nxt[int(rng.choice(len(nxt), p=weights / weights.sum()))]
        route.append((b, c, None))
        length += net.graph[b][c][0].length
    layout.route = route


def route_points(layout: RoadLayout, step: float = 5.0) -> np.ndarray:
    """(M, 2) points along the ego route's first lanes, from the start."""
    pts = []
    for a, b, _ in layout.route:
        lane = layout.network.graph[a][b][0]
        s = np.arange(0, lane.length, step)
        pts.append(lane_points(lane, s)[0])
    return np.concatenate(pts) if pts else np.zeros((0, 2))


EGO_SPEED = {"town": 12.5, "highway": 25.0, **{k: v[0] for k, v in ENV_SPEEDS.items()}}


def build_layout(scenario: str, seed: int, duration_s: float, margin_m: float) -> RoadLayout:
    """The road layout of a scenario, with an ego route for `duration_s` of driving at the
    scenario's cruise speed (plus slack); the world reaches `margin_m` beyond the route."""
    rng = np.random.default_rng([seed, 0x72])
    distance_m = duration_s * EGO_SPEED[scenario]
    need = distance_m * 1.3 + 200.0
    if scenario == "town":
        layout = build_town(seed)
        # start on a street near the centre of the town
        streets = sorted(
            (a, b)
            for a, tos in layout.network.graph.items()
            for b in tos
            if ">" in a and "~" not in a
        )
        centers = np.array(
            [
                lane_points(
                    layout.network.graph[a][b][0], layout.network.graph[a][b][0].length / 2
                )[0]
                for a, b in streets
            ]
        )
        near = np.argsort(np.linalg.norm(centers, axis=1))[:8]
        a, b = streets[int(near[int(rng.integers(len(near)))])]
        layout.route = [(a, b, None)]
        layout.start_s = layout.network.graph[a][b][0].length * 0.3
        plan_route(layout, need, rng, straight_weight=1.5)
        return layout
    if scenario == "highway":
        return build_highway(seed, need + margin_m)
    if scenario not in SCENARIOS:
        raise ValueError(scenario)
    layout = build_env_scenario(scenario, seed)
    plan_route(layout, need, rng)
    pts = route_points(layout)
    lane0 = layout.network.graph[layout.route[0][0]][layout.route[0][1]][0]
    # the world reaches as far as the sensor sees from the driven part of the route
    driven = pts[: int((distance_m * 1.1 + 100.0 + layout.start_s) / 5.0) + 1]
    behind = lane_points(lane0, 0.0, 0.0)[0][None] - _unit(float(lane_points(lane0, 0.0)[1])) * 60.0
    driven = np.concatenate([driven, behind])
    layout.extent = (
        *(driven.min(0) - margin_m),
        *(driven.max(0) + margin_m),
    )
    return layout
