"""highway-env lanes, vectorised: positions and headings along a lane, its tightest radius, and
the lane shapes the generators build roads from (arcs, fillets between two headings, S-bends).

Lateral coordinates follow highway-env: positive is to the left of the lane direction in the
world's x-y plane (z up).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane

# line types of a lane's two sides [right, left], as the generators spell them
N, S, C, CL = LineType.NONE, LineType.STRIPED, LineType.CONTINUOUS, LineType.CONTINUOUS_LINE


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


def heading_vector(angle: float) -> np.ndarray:
    """The unit vector of a heading."""
    return np.array([math.cos(angle), math.sin(angle)])


def wrap_angle(a):
    """Angles wrapped into [-pi, pi)."""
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
    d_in, d_out = heading_vector(heading_in), heading_vector(heading_out)
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    theta = abs(float(wrap_angle(heading_out - heading_in)))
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
