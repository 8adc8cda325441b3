"""A part of a sequence generated apart (`generate_part`), staged for the part that writes the
log to append (`generate_sequence(..., staged=)`).

A staged part is a folder, written to a temporary sibling and renamed when complete:
`points.arrow`, the frames' points as an Arrow IPC file of the log's points schema, one record
batch per frame (uncompressed: appending it costs a read of the file, no decoding), as
`logs.points_table` makes them, so the log gets the bytes `LogWriter.write_frame` would have
written; and `frames.npz`, the part's frames, timestamps and poses and its totals (label
counts, points, the ego's path) for the sequence's meta.json and top-down figure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ..atomic import Publishing

N_LABELS = 256  # label counts are kept for ids 0..255 (and at least the taxonomy's)

POINTS = "points.arrow"
FRAMES = "frames.npz"
POLL_S = 0.05


def failed_marker(path: str | Path) -> Path:
    """The file beside a part's folder that says its job failed (nothing will come)."""
    path = Path(path)
    return path.with_name(f"{path.name}.failed")


class PartWriter(Publishing):
    """Frames [first, stop) of a sequence, in order, into the staging folder `path`; use as a
    context manager (an exception inside the block removes the partial folder)."""

    def __init__(self, path: str | Path, first: int, stop: int, rate_hz: float):
        from ..atomic import tmp_sibling
        from ..logs import points_schema
        from ..taxonomy import Taxonomy

        self.path, self.first, self.stop, self.rate_hz = Path(path), first, stop, rate_hz
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = tmp_sibling(self.path)
        self._tmp.mkdir()
        self.schema = points_schema()
        self._sink = pa.OSFile(str(self._tmp / POINTS), "wb")
        self._ipc = pa.ipc.new_file(self._sink, self.schema)
        n = stop - first
        self.poses = np.zeros((n, 4, 4))
        self.timestamps = np.zeros(n)
        self.n_points = np.zeros(n, np.int64)
        self.counts = np.zeros(max(len(Taxonomy.load("carla").classes), N_LABELS), np.int64)
        self._next = first

    def write_frame(self, frame: int, pose: np.ndarray, sweep) -> None:
        """Sweep `frame` (the next one) at `pose`, as `generate_sequence` would log it."""
        from ..logs import points_table

        if frame != self._next or frame >= self.stop:
            raise ValueError(f"frame {frame} is not the next one of the part ({self._next})")
        table = points_table(
            self.schema, None, frame, sweep.xyz, sweep.t, sweep.instance, sweep.label
        )
        # one batch a frame, an empty frame's too (a table of no rows has no batches)
        columns = [column.chunk(0) for column in table.columns]
        self._ipc.write_batch(pa.RecordBatch.from_arrays(columns, schema=self.schema))
        k = frame - self.first
        self.poses[k] = pose
        self.timestamps[k] = frame / self.rate_hz  # as generate_sequence stamps it
        self.n_points[k] = len(sweep.xyz)
        self.counts += np.bincount(sweep.label, minlength=len(self.counts))[: len(self.counts)]
        self._next += 1

    def close(self) -> Path:
        from ..atomic import replace_dir

        self._ipc.close()
        self._sink.close()
        if self._next != self.stop:
            raise ValueError(f"the part ends at frame {self._next}, not {self.stop}")
        np.savez(
            self._tmp / FRAMES,
            first=np.int64(self.first),
            stop=np.int64(self.stop),
            timestamps=self.timestamps,
            poses=self.poses,
            n_points=self.n_points,
            counts=self.counts,
        )
        replace_dir(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        from ..atomic import remove

        try:
            self._ipc.close()
            self._sink.close()
        finally:
            remove(self._tmp)


class StagedPart:
    """A complete staged part: its frame range, totals and path, and `append_to(writer)`."""

    @classmethod
    def when_complete(cls, path: str | Path) -> StagedPart:
        """The part at `path` once its job has renamed it into place (polled); an error if
        its job failed."""
        import time

        path = Path(path)
        while not path.is_dir():
            if failed_marker(path).exists():
                raise RuntimeError(f"the part of frames it needs failed: {path.name}")
            time.sleep(POLL_S)
        return cls(path)

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with np.load(self.path / FRAMES) as z:
            self.first, self.stop = int(z["first"]), int(z["stop"])
            self.timestamps, self.poses = z["timestamps"], z["poses"]
            self.n_points_per_frame, self.counts = z["n_points"], z["counts"]
        self.n_points = int(self.n_points_per_frame.sum())
        self.path_xy = self.poses[:, :2, 3]

    def append_to(self, writer) -> int:
        """Write the part's frames into `writer` (a LogWriter), in order; the frame after."""
        # read a batch at a time (not mapped: the memory a sequence takes does not grow with
        # its frames)
        with pa.OSFile(str(self.path / POINTS)) as source:
            reader = pa.ipc.open_file(source)
            if reader.num_record_batches != self.stop - self.first:
                raise ValueError(f"{self.path}: {reader.num_record_batches} frames staged")
            for k in range(reader.num_record_batches):
                points = reader.get_batch(k)
                if points.num_rows != self.n_points_per_frame[k]:
                    raise ValueError(f"{self.path}: frame {self.first + k} is incomplete")
                writer.write_points(self.first + k, self.timestamps[k], self.poses[k], points)
        return self.stop
