"""Where a `bevbuild-log/1` comes from: the procedural world, or a recorded sequence that one of
the importers read. The one list of the importers' formats, light to import (no numpy), so the
log format, the import stage and the CLI's `--format` choices all read it.

A format names its reader class as `module:Class`; the class is imported only when a sequence
of that format is opened (bevbuild/importers/formats.py). Each reader class carries its format
name as the attribute `format`, which must equal its key here.
"""

from __future__ import annotations

# format name -> the reader of one sequence folder of that format
IMPORTERS = {
    "semantickitti": "bevbuild.importers.semantickitti:SemanticKittiSequence",
    "carla": "bevbuild.importers.carla:CarlaSequence",
    "nuscenes": "bevbuild.importers.nuscenes:NuScenesScene",
}
FORMATS = tuple(IMPORTERS)  # what `import-logs --format` accepts
SOURCES = ("procedural", *FORMATS)  # what a log's `source` may be (generate-world: procedural)
