"""The procedural road world (`bevbuild generate-world`): highway-env road networks, a 3D
world labelled with CARLA's semantic tags, and a ray-cast semantic LiDAR driving through it.

The stage: `generate` (`generate_world`: which sequences, the logs already complete, one job
per sequence, the closing table) over `sequence` (`generate_sequence`, one log: the world,
the sweeps, the writer thread) and `memory` (the estimate and the bounds checked before any
work). Roads: `roads` (`build_layout`) over `layout` (the `RoadLayout`), `lanes` (lane
geometry), `town_roads`, `highway_roads`, `env_roads` (the generators) and `routes`.
The static world (`sequence.build_static_world`): `builder` (its state and occupancy
raster), `mesh` (the labelled mesh and its primitives), `lane_strips`, `surfaces`,
`furniture` and the dressings `town_dressing`, `highway_dressing`, `verges`; `ground` (the
rolling ground, and the embankments beside a highway). The rest: `bodies` (vehicle and
pedestrian bodies), `traffic` (with the pedestrians) over `vehicles`, `lidar`, `casting`
(the casts, in-process or one sweep ahead in a second process), `figure`. The tag ids every
part labels with are `bevbuild/carla_tags.py`. Map: docs/world.md.
"""

from ..recipe import SCENARIOS
from .generate import generate_sequence, generate_world

__all__ = ["SCENARIOS", "generate_sequence", "generate_world"]
