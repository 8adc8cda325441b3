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
from .jobs import AccumulateJob, OdometryJob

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

    kept = {f.name: getattr(job, f.name) for f in fields(job) if f.name not in ("store", "threads")}
    return {"job": kept, "log": fingerprint(Path(job.log)), "version": __version__}


class Partial:
    """`WORKSPACE/bev/.partial/`: what a run of accumulate finished before it was cut off, kept
    until its splits are complete, so a rerun does only what is missing.

    - `odometry/<sequence>.npz`: the phase-1 result of a sequence, with the digest of its job
      and log (bevbuild.npz_tree: JSON and plain arrays, read without pickle, so a file
      planted there cannot run code; one that is not a tree of this job is recomputed);
    - `<split>.zarr`: the split's store while it is built (the final layout; renamed into
      place when every sequence is in) and `<split>.json`: the digest of its layout and the
      results of the sequences whose rows are completely written.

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

    def store(self, split: str) -> Path:
        return self.root / f"{split}.zarr"

    def _manifest(self, split: str) -> Path:
        return self.root / f"{split}.json"

    @staticmethod
    def layout_key(layout: dict, jobs: list[AccumulateJob]) -> str:
        """The digest of a split's store (its shape, per-sample arrays) and of its jobs."""
        return digest({"layout": layout, "jobs": [log_identity(j) for j in jobs]})

    def resume(self, split: str, key: str) -> dict[str, dict] | None:
        """{sequence: result} of the sequences already in the split's store if it was begun
        with this key; else None, with any other store of the split removed."""
        import json

        from ..atomic import remove

        try:
            state = json.loads(self._manifest(split).read_text())
        except (OSError, ValueError):
            state = None
        if isinstance(state, dict) and state.get("key") == key and self.store(split).is_dir():
            return dict(state.get("done", {}))
        remove(self._manifest(split))
        remove(self.store(split))
        return None

    def begin(self, split: str, key: str) -> None:
        """Record that the split's store is created (call once it is, arrays and all)."""
        self._write(split, key, {})

    def add(self, split: str, key: str, done: dict[str, dict]) -> None:
        """Record the sequences whose rows are completely written."""
        self._write(split, key, done)

    def _write(self, split: str, key: str, done: dict) -> None:
        from ..atomic import write_json

        write_json(self._manifest(split), {"key": key, "done": done})

    def publish(self, split: str, dest: str | Path) -> None:
        """Move the complete store to `dest` (replacing what is there), forget its manifest."""
        from ..atomic import remove, replace_dir

        replace_dir(self.store(split), dest)
        remove(self._manifest(split))

    def finish(self, sequences: list[str]) -> None:
        """Drop the odometry of `sequences` (their splits are complete) and empty folders."""
        for name in sequences:
            self._odometry_path(name).unlink(missing_ok=True)
        self._drop_legacy()
        for d in (self.root / "odometry", self.root):
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty: another split's partial work stays
