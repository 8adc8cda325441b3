"""One writer per workspace, and writable outputs checked before the work starts.

A command that writes into a workspace takes its lock, the file `WORKSPACE/.bevbuild.lock`
created with O_EXCL and holding the writer's PID, host, process start time and command line.
A second writer is refused in one line (`workspace is in use by PID …`). The stale-lock
rule: a lock left by a process of this host that no longer runs (a SIGKILL, a power cut),
or whose PID now belongs to a process started later, is taken over; a lock of another
host (a shared disk) cannot be checked from here, so it is named with the way to clear it.
Commands that only read (validate, show, taxonomy show/query) take no lock.

Before any work, every output folder of the command is checked: each must be a directory
(or creatable under one) where a file can be created, so a read-only disk or a `bev` that is
a file fails in one line at the start, not after an hour of work.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from .errors import BevbuildError

LOCK_NAME = ".bevbuild.lock"
YOUNG_S = 5.0  # an unreadable lock younger than this may be one being written: in use

_held: dict[Path, int] = {}  # locks this process holds, with a count (re-entrant)
_created: dict[Path, Path] = {}  # lock -> the top-most workspace folder its acquire created


def _start_time(pid: int) -> str | None:
    """The start time of `pid` in clock ticks since boot (Linux), or None where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]  # field 22 of proc(5), after the command


def _pid_max() -> int:
    try:
        return int(Path("/proc/sys/kernel/pid_max").read_text())
    except (OSError, ValueError):
        return 1 << 22  # Linux's largest


def _alive(pid: int) -> bool:
    """Whether process `pid` runs; only a pid a process can have (1..pid_max) is asked
    about: kill(0) and kill(-1) signal groups, and always succeed."""
    if isinstance(pid, bool) or not 0 < pid <= _pid_max():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


def _is_stale(holder: dict | None, age_s: float) -> bool:
    if holder is None:
        return age_s > YOUNG_S
    if holder.get("host") != socket.gethostname():
        return False
    pid = holder.get("pid")
    if not isinstance(pid, int) or not _alive(pid):
        return True  # (a pid no process can have: 0, -1, 1e20, "x")
    started = holder.get("started_ticks")
    return started is not None and _start_time(pid) not in (None, started)


def _read(path: Path) -> tuple[dict | None, float, str | None]:
    """(the holder, the lock's age in seconds, its text); age -1 when there is no lock."""
    try:
        text, age = path.read_text(), time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return None, -1.0, None
    except (OSError, UnicodeDecodeError):
        return None, 0.0, None
    try:
        holder = json.loads(text)
    except ValueError:
        return None, age, text
    return (holder if isinstance(holder, dict) else None), age, text


def _take_stale(path: Path, seen: str | None) -> None:
    """Remove the stale lock whose text was `seen`, and only it: it is renamed aside first,
    and put back when it turns out to be a fresh lock another process took meanwhile."""
    aside = path.with_name(f"{path.name}.stale-{os.getpid()}")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    try:
        if aside.read_text() != seen:
            with contextlib.suppress(OSError):  # taken again meanwhile, or no hard links
                os.link(aside, path)
    finally:
        aside.unlink(missing_ok=True)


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


def acquire(root: str | Path) -> Path:
    """Take the lock of the workspace at `root` (creating the folder); a BevbuildError when
    another live process holds it or the workspace cannot be written."""
    root = Path(root).absolute()
    path = root / LOCK_NAME
    if path in _held:
        _held[path] += 1
        return path
    created = _check_root(root)
    if created is not None:
        _created[path] = created
    me = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started_ticks": _start_time(os.getpid()),
        "command": " ".join(["bevbuild", *sys.argv[1:]])[:200],
        "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    for _ in range(3):  # a stale lock is removed, then the lock is taken again
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder, age, seen = _read(path)
            if age < 0:  # released meanwhile
                continue
            if not _is_stale(holder, age):
                who = f"PID {holder.get('pid')}" if holder else "another process"
                what = f" on {holder.get('host')} (`{holder.get('command')}`, since" \
                    f" {holder.get('since')})" if holder else ""  # fmt: skip
                raise BevbuildError(
                    f"workspace is in use by {who}{what}; wait for it to finish, or remove"
                    f" {path} if no such process runs",
                    root,
                ) from None
            _take_stale(path, seen)
            continue
        except OSError as exc:
            raise BevbuildError(f"the workspace is not writable ({exc.strerror})", root) from None
        try:
            with os.fdopen(fd, "w") as f:
                f.write(json.dumps(me) + "\n")
        except OSError as exc:  # a full disk: no empty lock is left behind
            with contextlib.suppress(OSError):
                path.unlink()
            raise BevbuildError(
                f"cannot write the workspace lock ({exc.strerror}); free some space", path
            ) from None
        _held[path] = 1
        return path
    raise BevbuildError(f"could not take the workspace lock {path}", root)


def release(path: Path) -> None:
    """Give back a lock `acquire` returned (the file goes when the last holder releases)."""
    count = _held.get(path, 0)
    if count > 1:
        _held[path] = count - 1
        return
    _held.pop(path, None)
    holder, _, _ = _read(path)
    if holder is not None and holder.get("pid") == os.getpid():
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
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
