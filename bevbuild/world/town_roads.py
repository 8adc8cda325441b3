"""The procedural town: a jittered grid of streets (one lane each way) and avenues (two each
way), some streets removed, some bent into S-curves, corners rounded into curves;
intersections with turn lanes of highway-env's `CircularLane`s. Traffic keeps right.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork

from .lanes import CL, N, S, bump_lane, fillet, heading_vector, wrap_angle
from .layout import DIRS, EGO_SPEED, OPPOSITE, PI2, URBAN_DASH, Edge, Intersection, RoadLayout

TOWN_LANE_WIDTH = 3.5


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
        u = heading_vector(DIRS[d])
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
