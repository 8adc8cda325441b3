"""The road layout of a scenario (`build_layout`): its network, from the generator of its kind,
and the ego's route for the sequence's duration.

- `town` (town_roads.py), `highway` (highway_roads.py): procedural;
- `merge`, `intersection`, `roundabout`, `racetrack`, `exit` (env_roads.py): the road networks
  of highway-env's environments of those names, unchanged; where the ego's route reaches a
  dead end, the road continues straight on (an extension lane, routes.py) so any number of
  frames can be driven.
"""

from __future__ import annotations

import numpy as np

from ..recipe import SCENARIOS
from .env_roads import build_env_scenario
from .highway_roads import build_highway
from .lanes import heading_vector, lane_points
from .layout import EGO_SPEED, RoadLayout
from .routes import plan_route, route_points
from .town_roads import build_town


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
    behind = (
        lane_points(lane0, 0.0, 0.0)[0][None]
        - heading_vector(float(lane_points(lane0, 0.0)[1])) * 60.0
    )
    driven = np.concatenate([driven, behind])
    layout.extent = (
        *(driven.min(0) - margin_m),
        *(driven.max(0) + margin_m),
    )
    return layout
