"""Vehicle and pedestrian bodies, shared by the parked vehicles of the static world, the traffic
and the LiDAR (which intersects moving bodies analytically).
"""

from __future__ import annotations

import numpy as np

from ..carla_tags import BUS, CAR, PEDESTRIAN, TRUCK
from .mesh import boxes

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
