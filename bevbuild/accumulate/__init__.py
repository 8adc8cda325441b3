"""The accumulate stage: sensor logs -> BEV datasets `WORKSPACE/bev/<split>.zarr` (paper §3.3-3.4).

For each split of the recipe and each of its sequences: odometry (KISS-ICP, Open3D ICP or
ground truth) with its trajectory error where the log has ground truth; present frames by
distance travelled; x (past->present) and x* (past->future) accumulated in the ego frame of
the present, heading up, without points more than `max_height_m` above the ground or
sufficiently similar to `dynamic`; binned into per-cell class counts (or dense embeddings
for open-vocabulary logs); the training split augmented.

Modules, in the order the stage reads them:

- `stage`: `accumulate()`, the stage as a table of contents over the modules below.
- `inputs`: the run as one `Context`, checked before any work (splits, method, logs, the
  memory a task needs); sensor facts a log may not state; `SweepReader`, a log's sweeps with
  only the columns accumulate uses.
- `work`: the two per-sequence tasks (odometry, accumulation), streaming over frames, and
  both phases' jobs on one `bevbuild.executor.TaskQueue` (accumulation as soon as a
  sequence's odometry is in).
- `odometry`: phase 1: its jobs, poses (KISS-ICP with its first-motion search, Open3D ICP),
  trajectory errors (ATE, KITTI relative errors), the odometry.json entries.
- `samples`: phase 2: present frames and their windows, its jobs (runs of samples), each
  sequence's staged rows, the splits assembled and published.
- `sweeps`: which points of a sweep are kept (`SweepFilter`, the `dynamic` filter's fit) and
  one sweep as a fine world map (filtered, in the world frame).
- `ground_removal`: the points registered (not ground: by label, or geometric).
- `bev`: the grid, the fine world map and the binning primitives.
- `binning`: one sample's x and x* for every augmented copy.
- `augment`: rotation, translation, zoom and quadratic warp of point coordinates.
- `resume`: `Partial` (`bev/.partial/`, what a cut-off run finished) and `digest`.
- `attributes`: `HASHED_SECTIONS`, `accumulate_hash` and the dataset attributes.
- `report`: progress bars, the tables, the ground-truth fallback warning.
"""

from .attributes import HASHED_SECTIONS, accumulate_hash
from .odometry import odometry_fallback
from .report import print_tables, warn_fallback
from .stage import accumulate

__all__ = [
    "HASHED_SECTIONS",
    "accumulate",
    "accumulate_hash",
    "odometry_fallback",
    "print_tables",
    "warn_fallback",
]
