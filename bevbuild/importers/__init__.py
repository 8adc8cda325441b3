"""`import-logs`: recorded LiDAR sequences into `bevbuild-log/1`, the format the procedural world
writes, so every later stage treats real and simulated data alike.

Formats (one module each, a class with `__len__` / `__getitem__` over one sequence folder,
registered by name in bevbuild/log_sources.py): `semantickitti` (the SemanticKITTI layout,
`sequences/NN/`) and `carla` (CARLA semantic-LiDAR recordings). See docs/importing.md for the
layouts and what maps to what.

The stage is `stage.py`; `formats.py` opens a sequence with its format's reader, `labels.py`
checks label ids against the taxonomy, `frames.py` streams the frames into the log,
`notes.py` holds the warnings and `output.py` the name, provenance and summary.
"""

from ..log_sources import FORMATS
from .formats import open_source, reader_class
from .labels import map_labels
from .notes import ImportLogsWarning
from .stage import import_logs

__all__ = [
    "FORMATS",
    "ImportLogsWarning",
    "import_logs",
    "map_labels",
    "open_source",
    "reader_class",
]
