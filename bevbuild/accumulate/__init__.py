"""The accumulate stage: sensor logs -> BEV datasets `WORKSPACE/bev/<split>.zarr` (paper §3.3-3.4).

For each split of the recipe and each of its sequences: odometry (KISS-ICP, Open3D ICP or
ground truth) with its trajectory error where the log has ground truth; present frames by
distance travelled; x (past->present) and x* (past->future) accumulated in the ego frame of
the present, heading up, without points more than `max_height_m` above the ground or
sufficiently similar to `dynamic`; binned into per-cell class counts (or dense embeddings
for open-vocabulary logs); the training split augmented. Modules:

- `stage`: `accumulate()`, the stage as a table of contents over the modules below.
- `inputs`: the splits, the method and the logs of a run, checked before any work.
- `odometry_phase`: phase 1 in this process: jobs, resume, the odometry.json entries.
- `sample_phase`: sample windows, each sequence's staged rows, phase 2's jobs (runs of
  samples), assembling and publishing the splits.
- `attributes`: `HASHED_SECTIONS`, `accumulate_hash` and the dataset attributes.
- `report`: progress bars, the tables, the ground-truth fallback warning.
- `jobs`: the tasks' jobs (frozen dataclasses) and `METHODS`.
- `running`: both phases' jobs on one `bevbuild.executor.TaskQueue` (accumulation as
  soon as a sequence's odometry is in).
- `tasks`: the two per-sequence tasks (odometry, accumulation), streaming over frames.
- `resume`: `Partial` (`bev/.partial/`, what a cut-off run finished) and `digest`.
- `sensor_meta`: sensor facts a log may not state (mount height, range, period, deskew).
- `odometry`: poses and trajectory errors (ATE, KITTI relative errors).
- `initial_motion`: KISS-ICP's first motion, searched once a sequence (no ground truth).
- `ground_removal`: the points registered (not ground: by label, or geometric).
- `dynamic`: the `dynamic` filter's fit.
- `samples`: present frames and their windows.
- `reading`: `SweepReader`, a log's sweeps with only the columns accumulate uses.
- `sweeps`: one sweep as a fine world map (filtered, in the world frame).
- `bev`: the grid, the fine world map and the binning primitives.
- `binning`: one sample's x and x* for every augmented copy.
- `augment`: rotation, translation, zoom and quadratic warp of point coordinates.
- `memory`: what a task needs, checked before anything is allocated.
"""

from .attributes import HASHED_SECTIONS, accumulate_hash
from .jobs import METHODS
from .odometry_phase import odometry_fallback
from .report import print_tables, warn_fallback
from .stage import accumulate

__all__ = [
    "HASHED_SECTIONS",
    "METHODS",
    "accumulate",
    "accumulate_hash",
    "odometry_fallback",
    "print_tables",
    "warn_fallback",
]
