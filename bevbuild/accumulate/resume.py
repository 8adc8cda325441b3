"""Resuming an interrupted run of accumulate: `Partial`, the store of what it finished
(`WORKSPACE/bev/.partial/`), keyed by `digest` of each job and the identity of its log."""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..hashing import short
from .odometry import OdometryJob
from .samples import AccumulateJob

Job = OdometryJob | AccumulateJob


def digest(obj: Any) -> str:
    """A short hash of nested dicts, lists, dataclasses, numpy arrays and scalars: what a job
    is made of."""
    h = hashlib.sha256()

    def feed(o: Any) -> None:
        if is_dataclass(o) and not isinstance(o, type):  # by its class and fields
            h.update(type(o).__name__.encode() + b"(")
            feed({f.name: getattr(o, f.name) for f in fields(o)})
            h.update(b")")
        elif isinstance(o, dict):
            h.update(b"{")
            for k in sorted(o):
                h.update(repr(k).encode() + b":")
                feed(o[k])
            h.update(b"}")
        elif isinstance(o, list | tuple):
            h.update(b"[")
            for v in o:
                feed(v)
            h.update(b"]")
        elif isinstance(o, np.ndarray):
            a = np.ascontiguousarray(o)
            h.update(f"<{a.dtype.str}{a.shape}>".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(o).encode() + b",")

    feed(obj)
    return short(h)


def log_identity(job: Job) -> dict:
    """The job without where it writes or how many threads it uses, plus the identity of
    its log (sizes and mtimes of its files) and of the software."""
    from .. import __version__
    from ..content import fingerprint
    from .attributes import DATASET_VERSION

    kept = {f.name: getattr(job, f.name) for f in fields(job) if f.name not in ("store", "threads")}
    log = fingerprint(Path(job.log))
    return {"job": kept, "log": log, "version": __version__, "dataset_version": DATASET_VERSION}


class Partial:
    """`WORKSPACE/bev/.partial/`: what a run of accumulate finished before it was cut off, kept
    until its splits are complete, so a rerun does only what is missing.

    - `odometry/<sequence>.npz`: the phase-1 result of a sequence, with the digest of its job
      and log (bevbuild.npz_tree: JSON and plain arrays, read without pickle, so a file
      planted there cannot run code; one that is not a tree of this job is recomputed);
    - `<split>/<sequence>.zarr`: the rows of a sequence in a split, in a store of their own
      (the split's layout, rows from 0), and `<split>/<sequence>.json`: its digest and the
      results of its parts whose rows are completely written;
    - `<split>.zarr`: the split assembled from them once every sequence is in, renamed into
      place when every split is.

    A digest that differs (another recipe, another log, another version) starts that part
    afresh; `finish` removes what a complete run used.
    """

    def __init__(self, bev: str | Path):
        self.root = Path(bev).absolute() / ".partial"

    # -- phase 1 --

    def _odometry_path(self, name: str) -> Path:
        return self.root / "odometry" / f"{name}.npz"

    def odometry(self, jobs: list[OdometryJob]) -> tuple[dict[str, dict], list[dict]]:
        """({name: result} of the jobs an earlier run finished, the jobs still to run)."""
        from ..npz_tree import NotATree, read_tree

        self._drop_legacy()
        done, todo = {}, []
        for job in jobs:
            path = self._odometry_path(job.name)
            saved = None
            if path.is_file():
                try:
                    saved = read_tree(path)
                except NotATree:
                    saved = None
            if (
                isinstance(saved, dict)
                and saved.get("key") == digest(log_identity(job))
                and isinstance(saved.get("result"), dict)
                and saved["result"].get("name") == job.name
            ):
                done[job.name] = saved["result"]
            else:
                todo.append(job)
        return done, todo

    def save_odometry(self, job: OdometryJob, result: dict) -> None:
        from ..npz_tree import write_tree

        write_tree(
            self._odometry_path(job.name), {"key": digest(log_identity(job)), "result": result}
        )

    def _drop_legacy(self) -> None:
        """Remove, unread, the pickles of older versions (`odometry/*.pkl`)."""
        folder = self.root / "odometry"
        if folder.is_dir():
            for path in folder.glob("*.pkl"):
                path.unlink(missing_ok=True)

    # -- phase 2 --

    def sequence_store(self, split: str, name: str) -> Path:
        return self.root / split / f"{name}.zarr"

    def _sequence_manifest(self, split: str, name: str) -> Path:
        return self.root / split / f"{name}.json"

    @staticmethod
    def sequence_key(layout: dict, job: AccumulateJob) -> str:
        """The digest of a sequence's rows of a split: their layout (per-sample arrays) and
        their job."""
        return digest({"layout": layout, "job": log_identity(job)})

    def resume_sequence(self, split: str, name: str, key: str) -> dict[str, dict] | None:
        """{part: result} of the parts of the sequence's rows already written if their store
        was begun with this key; else None, with any other store of them removed."""
        import json

        from ..atomic import remove

        try:
            state = json.loads(self._sequence_manifest(split, name).read_text())
        except (OSError, ValueError):
            state = None
        store = self.sequence_store(split, name)
        if isinstance(state, dict) and state.get("key") == key and store.is_dir():
            return dict(state.get("done", {}))
        remove(self._sequence_manifest(split, name))
        remove(store)
        return None

    def begin_sequence(self, split: str, name: str, key: str) -> None:
        """Record that the sequence's store is created (call once it is)."""
        self.add_parts(split, name, key, {})

    def add_parts(self, split: str, name: str, key: str, done: dict[str, dict]) -> None:
        """Record the parts whose rows are completely written."""
        from ..atomic import write_json

        write_json(self._sequence_manifest(split, name), {"key": key, "done": done})

    def store(self, split: str) -> Path:
        return self.root / f"{split}.zarr"

    def assemble(
        self,
        split: str,
        sequences: list[tuple[Path, int]],
        *,
        grid: int,
        mode: str,
        embedding_table: np.ndarray,
        attrs: dict,
        arrays: dict[str, np.ndarray],
    ) -> Path:
        """The split's store (made afresh) from its sequences' stores ((path, rows), in order):
        their chunk files linked in under the split's row numbers, so the bytes are theirs."""
        import os
        import shutil

        from ..atomic import remove
        from ..dataset import create_store, map_names, write_sample_arrays

        store = self.store(split)
        remove(store)
        remove(self.root / f"{split}.json")  # (the manifest of an older version)
        n = sum(rows for _, rows in sequences)
        create_store(store, n=n, grid=grid, mode=mode, embedding_table=embedding_table, attrs=attrs)
        if n:
            write_sample_arrays(store, arrays)
        offset = 0
        for path, rows in sequences:
            for name in map_names(mode):
                for chunk in (path / name).glob("c.*"):
                    first, rest = chunk.name.split(".", 2)[1:]
                    target = store / name / f"c.{offset + int(first)}.{rest}"
                    try:
                        os.link(chunk, target)
                    except OSError:  # a filesystem without hard links
                        shutil.copyfile(chunk, target)
            offset += rows
        return store

    def publish(self, split: str, dest: str | Path) -> None:
        """Move the complete store to `dest` (replacing what is there), then drop its
        sequences' stores."""
        from ..atomic import remove, replace_dir

        replace_dir(self.store(split), dest)
        remove(self.root / split)

    def finish(self, sequences: list[str]) -> None:
        """Drop the odometry of `sequences` (their splits are complete) and empty folders."""
        for name in sequences:
            self._odometry_path(name).unlink(missing_ok=True)
        self._drop_legacy()
        for d in (self.root / "odometry", self.root):
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty: another split's partial work stays
