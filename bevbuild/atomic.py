"""Write to a temporary path, rename when complete: nothing half-written is ever left."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import glob
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def tmp_sibling(path: Path) -> Path:
    """A fresh hidden temporary sibling of `path` (`.<name>.tmp-<pid>-<random>`): where a
    writer stages `path` before renaming it into place; `sweep_stale` and `clean_stale`
    recognise it by that name."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def pid_runs(pid: int) -> bool:
    """Whether process `pid` may still run: a temporary file named after it is left alone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # another user's process (or a pid we cannot ask about): left alone
    return True


def sweep_stale(path: Path, keep: Path | None = None) -> None:
    """Remove the temporary siblings of `path` (`.<name>.tmp-<pid>-*`) that a process no
    longer running left behind (a SIGKILL, a power cut), except `keep`; those of a running
    process (another writer of this host) stay."""
    path = Path(path)
    if not path.parent.is_dir():
        return
    for p in path.parent.glob(f".{glob.escape(path.name)}.tmp-*"):
        pid = p.name[len(path.name) + 6 :].split("-", 1)[0]
        if keep is not None and p == Path(keep):
            continue
        if pid.isdigit() and int(pid) != os.getpid() and not pid_runs(int(pid)):
            with contextlib.suppress(OSError):
                remove(p)


def remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def disk_full(exc: BaseException, path: Path, written: int = 0):
    """The BevbuildError for a write of `path` that failed on a full disk (ENOSPC, EDQUOT;
    torch and zarr raise their own types, so also any failure while the device has under
    1 MiB left), naming the path and the space; None for any other failure."""
    folder = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = None
    from .errors import BevbuildError

    full = isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)
    other = isinstance(exc, Exception) and not isinstance(exc, BevbuildError)
    if not full and not (other and free is not None and free < 2**20):
        return None

    done = f"{written / 1e6:.1f} MB of it written, " if written else ""
    left = f"{free / 1e6:.1f} MB" if free is not None else "no space"
    return BevbuildError(
        f"no space left on the device ({done}{left} free); free some space and rerun", path
    )


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary directory that replaces `path` only if the block completes; a full
    disk is one line naming `path` (`disk_full`), the temporary directory removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(path)
    tmp = tmp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException as exc:
        written = _size(tmp) if isinstance(exc, Exception) else 0
        shutil.rmtree(tmp, ignore_errors=True)
        full = disk_full(exc, path, written)
        if full is not None:
            raise full from None
        raise
    replace_dir(tmp, path)


_RENAME_EXCHANGE = 2  # renameat2's flag (linux/fs.h)
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the two existing paths `a` and `b` in one system call (Linux renameat2 with
    RENAME_EXCHANGE); False where the system or the file system has no such call."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        call = libc.renameat2
    except (OSError, AttributeError):
        return False
    call.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if call(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(src: str | Path, path: str | Path) -> None:
    """Put the complete directory `src` at `path` (a sibling), replacing what is there, so
    that `path` is never missing: the two are swapped in one system call where the system
    can (else the old one is renamed aside first), and the old one is removed once the new
    one is in place. What a crash leaves aside (a hidden `.tmp-` sibling) is swept by the
    next replacement of `path` (`sweep_stale`)."""
    src, path = Path(src), Path(path)
    sweep_stale(path, keep=src)
    if not (path.exists() or path.is_symlink()):
        src.rename(path)
        return
    if src.name.startswith(f".{path.name}.tmp-"):
        aside = src  # after the swap, src holds the old one under a name sweep_stale knows
    else:
        aside = tmp_sibling(path)
        src.rename(aside)
    if _exchange(aside, path):
        remove(aside)
        return
    old = tmp_sibling(path)
    path.rename(old)
    aside.rename(path)
    remove(old)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator[Any]:
    """Open a temporary file that replaces `path` only if the block completes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path)
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
    except BaseException as exc:
        written = tmp.stat().st_size if isinstance(exc, Exception) and tmp.exists() else 0
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        full = disk_full(exc, path, written)
        if full is not None:
            raise full from None
        raise
    os.replace(tmp, path)


def write_text(path: str | Path, text: str) -> None:
    with atomic_file(path, "w") as f:
        f.write(text)


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def clean_stale(parent: str | Path) -> None:
    """Remove temporary siblings an interrupted run left behind."""
    parent = Path(parent)
    if parent.is_dir():
        for p in parent.glob(".*.tmp-*"):
            remove(p)


class Publishing:
    """A writer into a temporary path that `close()` publishes and `abort()` discards: as a
    context manager, published when the block ends normally, discarded on an exception."""

    def close(self) -> Any:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
