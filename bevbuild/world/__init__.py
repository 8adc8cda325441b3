"""The procedural road world (`bevbuild generate-world`): highway-env road networks, a 3D
world labelled with CARLA's semantic tags, and a ray-cast semantic LiDAR driving through it.

The stage: `generate` (`generate_world`; one job per sequence, or a long one in parts) over
`sequences` (which ones), `kept_logs` (logs already complete), `parts` (where long sequences
are cut), `sequence` (`generate_sequence`, one log; `generate_part`, a part of one),
`staging` (a part's frames until its log appends them), `memory` (the estimate and the
bounds checked before any work), `background_writer` and `summary` (the closing table).
Roads: `roads` (`build_layout`) over `layout` (the `RoadLayout`), `lanes` (lane geometry),
`town_roads`, `highway_roads`, `env_roads` (the generators) and `routes`.
The static world: `scene` (`build_static_world`) over `builder` (its state), `mesh`,
`primitives`, `lane_strips`, `occupancy`, `surfaces`, `furniture` and the dressings
`town_dressing`, `highway_dressing`, `verges`, `embankments` (the land beside a highway).
The rest: `ground`, `bodies` (vehicle and pedestrian bodies), `traffic` over `vehicles` and
`pedestrians`, `lidar`, `casting` (the casts, in-process or one sweep ahead in a second
process), `figure`. The tag ids every part labels with are `bevbuild/carla_tags.py`. Map:
docs/world.md.
"""

from ..recipe import SCENARIOS
from .generate import generate_sequence, generate_world

__all__ = ["SCENARIOS", "generate_sequence", "generate_world"]
