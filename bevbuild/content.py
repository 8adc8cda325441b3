"""Content hashes of workspace files and folders: what `bevbuild run` keys its stages by.

The hash of a file is the SHA-256 of its bytes; of a folder, the hash of its files' relative
paths and hashes, in order. A copy, a `touch` or a rewrite with the same bytes leaves it
unchanged; a changed byte changes it. So that a rerun does not read every dataset again,
the hash of each file is cached with its size and modification time
(`WORKSPACE/.stamps/content.json`): a file whose size and mtime are those of the cache is
not read. The mtime only decides whether to read; what is recorded is always content.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .hashing import SHORT_HEX, short

MISSING = "missing"
FORMAT = "bevbuild-content-cache/1"


def _file_digest(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files(folder: Path):
    """(relative path, path) of every file below `folder`, in a fixed order."""
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for name in sorted(files):
            p = Path(root, name)
            yield p.relative_to(folder), p


def fingerprint(path: str | Path) -> str:
    """A cheap identity of what is at `path` (relative paths, sizes and mtimes of its files),
    for what only has to notice a change within one interrupted run (accumulate's
    `bev/.partial/`); the stages themselves are keyed by content (`ContentHashes`)."""
    path = Path(path)
    if not path.exists():
        return MISSING
    h = hashlib.sha256()
    if path.is_file():
        st = path.stat()
        h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
        return short(h)
    for rel, p in _files(path):
        st = p.stat()
        h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return short(h)


class ContentHashes:
    """Content hashes of paths, with the per-file cache at `cache` (None: no cache)."""

    def __init__(self, cache: str | Path | None = None):
        self.cache_path = None if cache is None else Path(cache)
        self._files: dict[str, list] = {}
        self._dirty = False
        if self.cache_path is not None and self.cache_path.is_file():
            try:
                data = json.loads(self.cache_path.read_text())
            except (OSError, ValueError):
                data = {}
            if isinstance(data, dict) and data.get("format") == FORMAT:
                files = data.get("files")
                self._files = files if isinstance(files, dict) else {}

    def _file(self, path: Path) -> str:
        st = path.stat()
        key = str(path.absolute())
        hit = self._files.get(key)
        if isinstance(hit, list) and hit[:2] == [st.st_size, st.st_mtime_ns]:
            return hit[2]
        digest = _file_digest(path)
        self._files[key] = [st.st_size, st.st_mtime_ns, digest]
        self._dirty = True
        return digest

    def of(self, path: str | Path) -> str:
        """A short content hash of the file or folder at `path`; "missing" when absent."""
        path = Path(path)
        if not path.exists():
            return MISSING
        if path.is_file():
            return self._file(path)[:SHORT_HEX]
        h = hashlib.sha256()
        for rel, p in _files(path):
            h.update(f"{rel}\0{self._file(p)}\n".encode())
        return short(h)

    def save(self) -> None:
        """Write the cache (entries of files that no longer exist are dropped)."""
        if self.cache_path is None or not self._dirty:
            return
        from .atomic import write_json

        files = {k: v for k, v in self._files.items() if Path(k).exists()}
        write_json(self.cache_path, {"format": FORMAT, "files": files})
        self._dirty = False
