"""One writer per workspace, and writable outputs checked before the work starts.

A command that writes into a workspace holds an exclusive `flock` on `WORKSPACE/.bevbuild.lock`,
which names the writer (PID, host, command line, start date) for the one-line refusal a second
writer gets (`workspace is in use by PID …`). The kernel drops the lock when its process dies
(a SIGKILL, a crash), so a lock file left behind holds nothing and is simply taken. Commands
that only read (validate, show, taxonomy show/query) take no lock.

Before any work, every output folder of the command is checked: each must be a directory
(or creatable under one) where a file can be created, so a read-only disk or a `bev` that is
a file fails in one line at the start, not after an hour of work.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from .errors import BevbuildError

LOCK_NAME = ".bevbuild.lock"

_held: dict[Path, list[int]] = {}  # lock -> [its descriptor, a count] (re-entrant)
_created: dict[Path, Path] = {}  # lock -> the top-most workspace folder its acquire created


def _close_in_child() -> None:
    """A forked child (a DataLoader worker) closes its copy of each held lock, so the lock
    dies with the process that took it, not with the last of its children."""
    for fd, _ in _held.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _held.clear()
    _created.clear()


os.register_at_fork(after_in_child=_close_in_child)


def _check_root(root: Path) -> Path | None:
    """Create the workspace folder if need be; the top-most folder created (None: none)."""
    if root.exists() and not root.is_dir():
        raise BevbuildError("the workspace is not a directory", root)
    top = None
    p = root
    while not p.exists() and p != p.parent:
        top, p = p, p.parent
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BevbuildError(
            f"cannot write here: cannot create the workspace ({exc.strerror})", root
        ) from None
    return top


def _remove_if_empty(root: Path, top: Path) -> None:
    """Remove the folders `acquire` created, from `root` up to `top`, where still empty (a
    command that failed before writing anything leaves no workspace behind)."""
    folder = root
    while True:
        try:
            folder.rmdir()
        except OSError:  # not empty: the command wrote something
            return
        if folder == top or folder == folder.parent:
            return
        folder = folder.parent


def _in_use(path: Path, root: Path) -> BevbuildError:
    """The refusal naming the writer that holds `path` (its file may still be being written)."""
    try:
        holder = json.loads(path.read_text())
    except (OSError, ValueError):
        holder = None
    if not isinstance(holder, dict):
        holder = None
    who = f"PID {holder.get('pid')}" if holder else "another process"
    what = f" on {holder.get('host')} (`{holder.get('command')}`, since" \
        f" {holder.get('since')})" if holder else ""  # fmt: skip
    return BevbuildError(
        f"workspace is in use by {who}{what}; wait for it to finish, or remove"
        f" {path} if no such process runs",
        root,
    )


def _lock_file(path: Path, root: Path) -> int:
    """A descriptor of `path` holding its exclusive flock; refused when another holds it. A
    file its holder removed on release, after this process opened it, is opened again."""
    for _ in range(3):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise BevbuildError(f"the workspace is not writable ({exc.strerror})", root) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _in_use(path, root) from None
        except OSError:
            os.close(fd)
            break
        with contextlib.suppress(FileNotFoundError):
            here, there = os.fstat(fd), os.stat(path)
            if (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino):
                return fd
        os.close(fd)
    raise BevbuildError(f"could not take the workspace lock {path}", root)


def acquire(root: str | Path) -> Path:
    """Take the lock of the workspace at `root` (creating the folder); a BevbuildError when
    another live process holds it or the workspace cannot be written."""
    root = Path(root).absolute()
    path = root / LOCK_NAME
    if path in _held:
        _held[path][1] += 1
        return path
    created = _check_root(root)
    if created is not None:
        _created[path] = created
    fd = _lock_file(path, root)
    me = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join(["bevbuild", *sys.argv[1:]])[:200],
        "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    try:
        os.ftruncate(fd, 0)
        data = (json.dumps(me) + "\n").encode()
        while data:
            data = data[os.write(fd, data) :]
    except OSError as exc:  # a full disk: no empty lock is left behind
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)
        raise BevbuildError(
            f"cannot write the workspace lock ({exc.strerror}); free some space", path
        ) from None
    _held[path] = [fd, 1]
    return path


def release(path: Path) -> None:
    """Give back a lock `acquire` returned (the file goes when the last holder releases)."""
    fd, count = _held.get(path, (None, 0))
    if count > 1:
        _held[path][1] = count - 1
        return
    _held.pop(path, None)
    if fd is not None:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # while still held, so no other writer's file is removed
        os.close(fd)
    top = _created.pop(path, None)
    if top is not None:
        _remove_if_empty(path.parent, top)


def check_writable(*folders: str | Path) -> None:
    """Each folder must be a directory, or creatable inside the nearest existing one, and a
    file must be creatable there: a one-line BevbuildError naming the folder otherwise.
    Nothing is left behind (the probe file is removed)."""
    for folder in folders:
        folder = Path(folder)
        existing = folder
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            what = (
                "is a file, not a folder" if existing == folder else f"is inside a file, {existing}"
            )
            raise BevbuildError(f"cannot write here: the output folder {what}", folder)
        try:
            fd, probe = tempfile.mkstemp(prefix=".bevbuild-probe-", dir=existing)
        except OSError as exc:
            raise BevbuildError(f"cannot write here ({exc.strerror})", existing) from None
        os.close(fd)
        os.unlink(probe)


def hold(ctx, ws, *writes: str | Path) -> None:
    """What a writing command does first: lock `ws` and check the folders it writes; the
    lock is released when the command ends (the click context closes), whatever happens."""
    path = acquire(ws.root)
    ctx.call_on_close(lambda: release(path))
    check_writable(*writes)
