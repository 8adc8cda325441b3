"""The frames of a source, streamed into a log writer one at a time (labels through the
taxonomy), advancing a progress bar."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .labels import map_labels


@dataclass
class Written:
    """What went into the log: points, labels mapped to unlabeled, the sensor positions."""

    points: int = 0
    unknown: int = 0
    positions: list[np.ndarray] = field(default_factory=list)  # of the frames with a pose


def write_frames(writer, source, taxonomy, policy: str, bar, task) -> Written:
    """Write every frame of `source` through `writer`, advancing `task` of `bar` by one a
    frame; unknown labels per `policy`."""
    unlabeled = taxonomy.by_name("unlabeled").id
    written = Written()
    for i in range(len(source)):
        frame = source[i]
        label, unknown = map_labels(frame.label, taxonomy, policy, unlabeled, frame.label_file)
        writer.write_frame(
            frame.frame,
            frame.timestamp,
            frame.pose,
            frame.xyz,
            frame.t,
            frame.instance,
            label=label,
        )
        written.points += len(frame.xyz)
        written.unknown += unknown
        if frame.pose is not None:
            written.positions.append(frame.pose[:3, 3].copy())
        bar.advance(task)
    return written
