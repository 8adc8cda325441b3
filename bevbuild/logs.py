"""The sensor-log format `bevbuild-log/1`: one directory per sequence, columnar (parquet).

- `meta.json`: format tag, sequence id, source (one of `log_sources.SOURCES`), taxonomy, sensor,
  seed, generator config.
- `frames.parquet`: frame int32, timestamp float64, pose 16 float64 (row-major sensor->world,
  null when unknown), n_points int32; one row per sweep.
- `points.parquet`: frame int32, x y z float32 (sensor frame), t float32 (time within the
  sweep), label uint16 (taxonomy id) or embedding fixed_size_list<float16>[D], instance uint32;
  sorted by frame, one row group per frame (empty frames have none).

Writing and reading stream frame by frame; a sequence is never held in memory whole.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__, log_checks
from .atomic import Publishing, remove, tmp_sibling
from .errors import BevbuildError
from .log_sources import SOURCES

LOG_FORMAT = "bevbuild-log/1"

FRAMES_SCHEMA = pa.schema(
    [
        ("frame", pa.int32()),
        ("timestamp", pa.float64()),
        ("pose", pa.list_(pa.float64(), 16)),
        ("n_points", pa.int32()),
    ]
)


def points_schema(embedding_dim: int | None = None) -> pa.Schema:
    fields = [
        ("frame", pa.int32()),
        ("x", pa.float32()),
        ("y", pa.float32()),
        ("z", pa.float32()),
        ("t", pa.float32()),
    ]
    if embedding_dim is None:
        fields.append(("label", pa.uint16()))
    else:
        fields.append(("embedding", pa.list_(pa.float16(), embedding_dim)))
    fields.append(("instance", pa.uint32()))
    return pa.schema(fields)


def points_table(
    schema: pa.Schema,
    embedding_dim: int | None,
    frame: int,
    xyz: np.ndarray,
    t: np.ndarray,
    instance: np.ndarray,
    label: np.ndarray | None = None,
    embedding: np.ndarray | None = None,
) -> pa.Table:
    """One frame's points as a table of `schema` (`points_schema(embedding_dim)`): what
    `LogWriter.write_frame` writes."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = len(xyz)
    cols: dict[str, pa.Array] = {
        "frame": pa.array(np.full(n, frame, dtype=np.int32)),
        "x": pa.array(xyz[:, 0]),
        "y": pa.array(xyz[:, 1]),
        "z": pa.array(xyz[:, 2]),
        "t": pa.array(np.asarray(t, dtype=np.float32).reshape(n)),
    }
    if embedding_dim is None:
        if label is None:
            raise ValueError("a closed-set log needs labels")
        cols["label"] = pa.array(np.asarray(label, dtype=np.uint16).reshape(n))
    else:
        if embedding is None:
            raise ValueError("an open-vocabulary log needs embeddings")
        emb = np.asarray(embedding, dtype=np.float16).reshape(n, embedding_dim)
        cols["embedding"] = pa.FixedSizeListArray.from_arrays(
            pa.array(emb.reshape(-1)), embedding_dim
        )
    cols["instance"] = pa.array(np.asarray(instance, dtype=np.uint32).reshape(n))
    return pa.table(cols, schema=schema)


@dataclass
class Frame:
    """One sweep. `xyz` is in the sensor frame; `pose` maps sensor to world (None if unknown)."""

    frame: int
    timestamp: float
    pose: np.ndarray | None
    xyz: np.ndarray  # (N, 3) float32
    t: np.ndarray  # (N,) float32, seconds within the sweep
    instance: np.ndarray  # (N,) uint32
    label: np.ndarray | None = None  # (N,) uint16 taxonomy ids, closed-set logs
    embedding: np.ndarray | None = None  # (N, D) float16, open-vocabulary logs

    def __len__(self) -> int:
        return len(self.xyz)


class LogWriter(Publishing):
    """Write a sequence frame by frame into a temporary folder; rename it into place on close.

    Use as a context manager: an exception inside the block removes the partial folder.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        sequence: str,
        source: str,
        taxonomy: str,
        sensor: dict[str, Any],
        seed: int | None = None,
        generator: dict[str, Any] | None = None,
        embedding_dim: int | None = None,
        embedding_model: str | None = None,
        extra: dict[str, Any] | None = None,
    ):
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = tmp_sibling(self.path)
        self._tmp.mkdir()
        self.embedding_dim = embedding_dim
        self.meta = {
            "format": LOG_FORMAT,
            "sequence": sequence,
            "source": source,
            "taxonomy": taxonomy,
            "sensor": sensor,
            "seed": seed,
            "generator": generator,
            "embedding_dim": embedding_dim,
            "embedding_model": embedding_model,
            "software": f"bevbuild {__version__}",
            **(extra or {}),
        }
        self._schema = points_schema(embedding_dim)
        # Dictionary pages only where values repeat (on float coordinates the attempt costs
        # more than the write); coordinates split by byte and every column LZ4, smaller and
        # faster than zstd on plain floats (benchmarks/README.md). Statistics on `frame`
        # only: the reader finds a frame's row group by them (`_row_groups_by_frame`).
        self._points = pq.ParquetWriter(
            self._tmp / "points.parquet",
            self._schema,
            compression="lz4",
            use_dictionary=["frame", "label", "instance"],
            column_encoding={axis: "BYTE_STREAM_SPLIT" for axis in "xyz"},
            write_statistics=["frame"],
        )
        self._frames: dict[str, list] = {"frame": [], "timestamp": [], "pose": [], "n_points": []}
        self._closed = False

    def write_frame(
        self,
        frame: int,
        timestamp: float,
        pose: np.ndarray | None,
        xyz: np.ndarray,
        t: np.ndarray,
        instance: np.ndarray,
        label: np.ndarray | None = None,
        embedding: np.ndarray | None = None,
    ) -> None:
        self._check_order(frame)
        table = points_table(
            self._schema, self.embedding_dim, frame, xyz, t, instance, label, embedding
        )
        self._write(frame, timestamp, pose, table)

    def write_points(
        self, frame: int, timestamp: float, pose: np.ndarray | None, points: pa.RecordBatch
    ) -> None:
        """A frame whose points are already a table of this log's points schema (as
        `points_table` makes them: what `write_frame` would write, byte for byte)."""
        self._check_order(frame)
        if not points.schema.equals(self._schema):
            raise ValueError(f"points of frame {frame} are not in the log's points schema")
        self._write(frame, timestamp, pose, pa.Table.from_batches([points]))

    def _check_order(self, frame: int) -> None:
        if self._frames["frame"] and frame <= self._frames["frame"][-1]:
            raise ValueError(f"frames must increase: {frame} after {self._frames['frame'][-1]}")

    def _write(self, frame: int, timestamp: float, pose: np.ndarray | None, table) -> None:
        n = table.num_rows
        if n:
            self._points.write_table(table, row_group_size=n)
        self._frames["frame"].append(int(frame))
        self._frames["timestamp"].append(float(timestamp))
        self._frames["pose"].append(
            None if pose is None else np.asarray(pose, dtype=np.float64).reshape(16).tolist()
        )
        self._frames["n_points"].append(n)

    def close(self) -> Path:
        if self._closed:
            return self.path
        self._points.close()
        pq.write_table(
            pa.table(self._frames, schema=FRAMES_SCHEMA),
            self._tmp / "frames.parquet",
            compression="zstd",
        )
        self.meta["n_frames"] = len(self._frames["frame"])
        self.meta["n_points"] = int(sum(self._frames["n_points"]))
        (self._tmp / "meta.json").write_text(json.dumps(self.meta, indent=2) + "\n")
        if self.path.exists():
            remove(self.path)
        self._tmp.rename(self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        if not self._closed:
            self._points.close()
            remove(self._tmp)
            self._closed = True


def _read_meta(path: Path) -> dict:
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise BevbuildError("missing meta.json: not a bevbuild-log/1 sequence", path)
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BevbuildError(f"invalid JSON: {exc}", meta_path) from None
    if not isinstance(meta, dict) or meta.get("format") != LOG_FORMAT:
        raise BevbuildError(f"format tag is not {LOG_FORMAT!r}", meta_path)
    return meta


class LogReader:
    """Random access to the frames of one sequence; reads one row group per frame.

    Opening checks meta.json, both schemas and the frame table (order, timestamps, rigid
    poses, one row group per frame holding its n_points) with validate's checks; reading a
    frame checks its coordinates are finite. The first problem is a BevbuildError naming
    the file, so no stage builds anything from a log `bevbuild validate` rejects.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.meta = _read_meta(self.path)
        for what in log_checks.meta_problems(self.meta):
            raise BevbuildError(what, self.path / "meta.json")
        self.embedding_dim = self.meta.get("embedding_dim")
        fp, pp = self.path / "frames.parquet", self.path / "points.parquet"
        try:
            frames = pq.read_table(fp)
            self._pf = pq.ParquetFile(pp)
        except (OSError, pa.ArrowException) as exc:
            raise BevbuildError(f"cannot read parquet: {exc}", self.path) from None
        for file, got, expected in (
            (fp, frames.schema, FRAMES_SCHEMA),
            (pp, self._pf.schema_arrow, points_schema(self.embedding_dim)),
        ):
            what = _schema_problem(got, expected)
            if what:
                raise BevbuildError(what, file)
        self.frame_ids = frames.column("frame").to_numpy().astype(np.int64)
        self.timestamps = frames.column("timestamp").to_numpy()
        self.n_points = frames.column("n_points").to_numpy().astype(np.int64)
        self.poses, known = _pose_matrix(frames)
        self.has_poses = bool(known.all())
        for what in (
            log_checks.order_problem(self.frame_ids),
            log_checks.timestamp_problem(self.timestamps),
            *log_checks.pose_problems(self.frame_ids, self.poses, known)[:1],
        ):
            if what:
                raise BevbuildError(what, fp)
        self._row_group_of = _row_groups_by_frame(self._pf, pp)
        self._check_row_groups(fp, pp)

    def _check_row_groups(self, fp: Path, pp: Path) -> None:
        """Every frame's points in its one row group, as many as frames.parquet says."""
        listed = dict(zip(self.frame_ids.tolist(), self.n_points.tolist(), strict=True))
        for frame in self._row_group_of:
            if frame not in listed:
                raise BevbuildError(
                    f"points of frame {frame} which frames.parquet does not list", pp
                )
        meta = self._pf.metadata
        for frame, n in listed.items():
            rg = self._row_group_of.get(frame)
            held = 0 if rg is None else meta.row_group(rg).num_rows
            if held != n:
                raise BevbuildError(
                    f"frame {frame}: n_points is {n} but points.parquet holds {held}", fp
                )

    @property
    def sequence(self) -> str:
        return str(self.meta.get("sequence", self.path.name))

    @property
    def taxonomy(self) -> str:
        return str(self.meta.get("taxonomy", "carla"))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        frame = int(self.frame_ids[i])
        pose = None if np.isnan(self.poses[i]).any() else self.poses[i]
        rg = self._row_group_of.get(frame)
        if rg is None:
            table = points_schema(self.embedding_dim).empty_table()
        else:
            table = self._pf.read_row_group(rg)
        xyz = np.stack([table.column(c).to_numpy() for c in "xyz"], axis=1).astype(np.float32)
        t = table.column("t").to_numpy().astype(np.float32)
        if not (np.isfinite(xyz).all() and np.isfinite(t).all()):
            what = log_checks.point_problem(
                frame, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "t": t}
            )
            raise BevbuildError(what, self.path / "points.parquet")
        out = Frame(
            frame=frame,
            timestamp=float(self.timestamps[i]),
            pose=pose,
            xyz=xyz.reshape(-1, 3),
            t=t,
            instance=table.column("instance").to_numpy().astype(np.uint32),
        )
        if "label" in table.column_names:
            out.label = table.column("label").to_numpy().astype(np.uint16)
        else:
            flat = table.column("embedding").combine_chunks().flatten().to_numpy()
            out.embedding = flat.astype(np.float16).reshape(len(xyz), -1)
        return out

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


def _row_groups_by_frame(pf: pq.ParquetFile, where: Path) -> dict[int, int]:
    """frame -> row group, from the row-group statistics (written by LogWriter)."""
    out: dict[int, int] = {}
    last = None
    col = pf.schema_arrow.get_field_index("frame")
    for rg in range(pf.metadata.num_row_groups):
        stats = pf.metadata.row_group(rg).column(col).statistics
        if stats is None or not stats.has_min_max or stats.min != stats.max:
            raise BevbuildError(f"row group {rg} does not hold exactly one frame", where)
        frame = int(stats.min)
        if frame in out:
            raise BevbuildError(f"frame {frame} is in two row groups", where)
        if last is not None and frame < last:
            raise BevbuildError(f"points not sorted by frame: frame {frame} after {last}", where)
        out[frame], last = rg, frame
    return out


# ---- validation ----------------------------------------------------------------------------


def _schema_problem(got: pa.Schema, expected: pa.Schema) -> str | None:
    """One line naming both schemas when they differ (wrong column names or types)."""
    if got.equals(expected):
        return None

    def one_line(schema: pa.Schema) -> str:
        return schema.to_string(show_schema_metadata=False).replace("\n", "; ")

    return f"schema is '{one_line(got)}', expected '{one_line(expected)}'"


def _pose_matrix(frames: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) poses (NaN where null) and (N,) whether each frame has one."""
    col = frames.column("pose").combine_chunks()
    n = len(col)
    known = ~np.asarray(col.is_null().to_numpy(zero_copy_only=False), bool)
    poses = np.full((n, 4, 4), np.nan)
    if known.any():
        flat = col.filter(pa.array(known)).flatten().to_numpy(zero_copy_only=False)
        poses[known] = np.asarray(flat, np.float64).reshape(-1, 4, 4)
    return poses, known


def validate_log(path: str | Path, taxonomy=None, max_problems: int = 50) -> list[str]:
    """Every problem of a log directory, one line each; empty when valid. Streams by frame."""
    from .taxonomy import Taxonomy

    path = Path(path)
    problems: list[str] = []

    def bad(where: Path | str, what: str) -> None:
        problems.append(f"{where}: {what}")

    try:
        meta = _read_meta(path)
    except BevbuildError as exc:
        return [str(exc)]
    for name in ("frames.parquet", "points.parquet"):
        if not (path / name).is_file():
            bad(path / name, "missing file")
    if problems:
        return problems
    for what in log_checks.meta_problems(meta):
        bad(path / "meta.json", what)
    emb_dim = meta.get("embedding_dim")
    if not isinstance(emb_dim, int | None) or isinstance(emb_dim, bool):
        return problems
    fp, pp = path / "frames.parquet", path / "points.parquet"
    try:
        frames = pq.read_table(fp)
    except (OSError, pa.ArrowException) as exc:
        bad(fp, f"unreadable parquet ({exc})")
        return problems
    try:
        pf = pq.ParquetFile(pp)
    except (OSError, pa.ArrowException) as exc:
        bad(pp, f"unreadable parquet ({exc})")
        return problems
    schema_problem = _schema_problem(frames.schema, FRAMES_SCHEMA)
    if schema_problem:
        bad(fp, schema_problem)
        return problems
    schema_problem = _schema_problem(pf.schema_arrow, points_schema(emb_dim))
    if schema_problem:
        bad(pp, schema_problem)
        return problems

    frame_ids = frames.column("frame").to_numpy().astype(np.int64)
    n_points = frames.column("n_points").to_numpy().astype(np.int64)
    for what in (
        log_checks.order_problem(frame_ids),
        log_checks.timestamp_problem(frames.column("timestamp").to_numpy()),
    ):
        if what:
            bad(fp, what)
    poses, known_pose = _pose_matrix(frames)
    for what in log_checks.pose_problems(frame_ids, poses, known_pose)[:max_problems]:
        bad(fp, what)
    if len(problems) >= max_problems:
        return problems[:max_problems]

    known = None
    if emb_dim is None and isinstance(meta.get("taxonomy", "carla"), str):
        try:
            known = Taxonomy.load(meta.get("taxonomy", "carla")).known
        except BevbuildError as exc:
            bad(path / "meta.json", f"taxonomy: {exc}")

    counts: dict[int, int] = {}
    last = None
    for rg in range(pf.metadata.num_row_groups):
        try:
            table = pf.read_row_group(rg)
        except (OSError, pa.ArrowException) as exc:
            bad(pp, f"row group {rg} unreadable ({exc})")
            break
        f = table.column("frame").to_numpy()
        if len(f) == 0:
            continue
        if f.min() != f.max():
            bad(pp, f"row group {rg} holds more than one frame")
        fid = int(f[0])
        if last is not None and fid <= last:
            bad(pp, f"points not sorted by frame: frame {fid} after {last}")
        last = fid
        counts[fid] = counts.get(fid, 0) + len(f)
        what = log_checks.point_problem(
            fid, {c: table.column(c).to_numpy() for c in log_checks.POINT_COLUMNS}
        )
        if what:
            bad(pp, what)
        if known is not None:
            what = log_checks.label_problem(fid, table.column("label").to_numpy(), known)
            if what:
                bad(pp, what)
        if len(problems) >= max_problems:
            return problems

    listed = dict(zip(frame_ids.tolist(), n_points.tolist(), strict=True))
    extra = sorted(set(counts) - set(listed))
    if extra:
        bad(pp, f"points of frame {extra[0]} which frames.parquet does not list")
    for fid, n in listed.items():
        if counts.get(fid, 0) != n:
            bad(fp, f"frame {fid}: n_points is {n} but points.parquet holds {counts.get(fid, 0)}")
            break
    return problems
