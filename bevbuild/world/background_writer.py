"""Frames handed to the LogWriter in a second thread, so writing overlaps the next sweep."""

from __future__ import annotations

import queue
import threading


class BackgroundWriter:
    """Hands frames to the LogWriter in a second thread, at most one frame ahead, so the
    parquet compression (which releases the GIL) overlaps the next sweep. Frames stay in
    order; an error in the writer comes back on the next frame or at the end."""

    def __init__(self, writer):
        self.writer = writer
        self.queue: queue.Queue = queue.Queue(maxsize=1)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="log-writer", daemon=True)

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            if self.error is None:
                try:
                    frame, ts, pose, xyz, t, instance, label = item
                    self.writer.write_frame(frame, ts, pose, xyz, t, instance, label=label)
                except BaseException as exc:  # re-raised in the main thread
                    self.error = exc

    def write_frame(self, *item) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(item)

    def __enter__(self) -> BackgroundWriter:
        self.thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.queue.put(None)
        self.thread.join()
        if exc_type is None and self.error is not None:
            raise self.error
