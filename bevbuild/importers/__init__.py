"""`import-logs`: recorded LiDAR sequences into `bevbuild-log/1`, the format the procedural world
writes, so every later stage treats real and simulated data alike.

Formats (one module each, a class with `__len__` / `__getitem__` over one sequence folder,
registered by name in bevbuild/log_sources.py): `semantickitti` (the SemanticKITTI layout,
`sequences/NN/`), `carla` (CARLA semantic-LiDAR recordings) and `nuscenes` (nuScenes-lidarseg,
one log per scene). See docs/importing.md for the layouts and what maps to what.

The stage is `stage.py`; `formats.py` opens a sequence (or a dataset's tree of them, the reader
class's `tree`) with its format's reader, `labels.py` checks label ids against the taxonomy,
`frames.py` streams the frames into the log, `notes.py` holds the warnings and `output.py` the
name, provenance, the inputs' fingerprint (what a rerun keeps) and the summary.
`json_tables.py` streams the rows of nuScenes' JSON tables.
"""

from ..log_sources import FORMATS
from .formats import open_source, open_tree, reader_class
from .labels import map_labels
from .notes import ImportLogsWarning
from .stage import import_logs, import_tree

__all__ = [
    "FORMATS",
    "ImportLogsWarning",
    "import_logs",
    "import_tree",
    "map_labels",
    "open_source",
    "open_tree",
    "reader_class",
]
