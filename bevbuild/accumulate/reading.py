"""The log's sweeps as accumulate reads them (`SweepReader`)."""

from __future__ import annotations

import numpy as np

from ..logs import Frame, LogReader


class SweepReader(LogReader):
    """`LogReader` reading only the columns accumulate uses (x, y, z, t and label or
    embedding: no instance ids, `Frame.instance` is None), on the calling thread, each
    column copied once; the same checks (a non-finite coordinate is the same error, raised
    by `LogReader`). About 70 % of the time of a full frame read on 32 x 1024 sweeps, which
    was a twentieth of KISS-ICP's time a sweep.

    `times=False` leaves the point times out too (`Frame.t` is None): odometry without
    deskewing does not use them (KISS-ICP ignores them when it does not deskew), and the
    column is an eighth of a sweep's reading."""

    def __init__(self, path, times: bool = True):
        super().__init__(path)
        self.times = bool(times)
        import pyarrow.parquet as pq

        # without pre-buffering: a row group of 5 columns in 1.17 ms, 1.36 with the defaults
        # (pyarrow 26); not memory-mapped, which was faster still (0.95 ms) but put the file's
        # pages in the process's resident memory, growing with the log
        self._pf = pq.ParquetFile(self.path / "points.parquet", pre_buffer=False)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        rg = self._row_group_of.get(int(self.frame_ids[i]))
        if rg is None:
            return super().__getitem__(i)
        what = "label" if self.embedding_dim is None else "embedding"
        columns = ["x", "y", "z", "t", what] if self.times else ["x", "y", "z", what]
        table = self._pf.read_row_group(rg, columns=columns, use_threads=False)
        xyz = np.empty((table.num_rows, 3), np.float32)
        for k, c in enumerate("xyz"):
            xyz[:, k] = table.column(c).to_numpy()
        t = None
        if self.times:
            t = np.array(table.column("t").to_numpy(), np.float32)  # (owned and writable)
        if not (np.isfinite(xyz).all() and (t is None or np.isfinite(t).all())):
            return super().__getitem__(i)  # (raises the log's error)
        pose = None if np.isnan(self.poses[i]).any() else self.poses[i]
        out = Frame(int(self.frame_ids[i]), float(self.timestamps[i]), pose, xyz, t, None)
        if what == "label":
            out.label = np.array(table.column("label").to_numpy(), np.uint16)
        else:
            flat = table.column("embedding").combine_chunks().flatten().to_numpy()
            out.embedding = np.array(flat, np.float16).reshape(len(xyz), -1)
        return out
