"""Casting a sequence's sweeps against its static mesh: in this process, or one sweep ahead in a
second process.

Open3D's `cast_rays` keeps the GIL while it casts on every core, so in one process the rest of
a sweep (the traffic step, the moving objects, the labels, the log write) waits for it and then
runs on one core while the other idles. `CastAhead` casts in a child process instead: the
generator hands it sweep f + 1's rays and works on sweep f meanwhile. The rays and the results
pass through a memory-mapped file, two slots, and only slot numbers through pipes. Same rays,
same scene: the same hits, byte for byte, as `InlineCaster` (tests/world/test_casting.py).

Both have one interface: `rays_buffer(f)` (the (N, 6) float32 array to write sweep f's rays
into), `submit(f)`, and `result(f)` (t_hit, primitive ids of sweep f), with at most two sweeps
submitted and not yet collected.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..errors import BevbuildError
from .mesh import Mesh

SLOTS = 2
JOIN_TIMEOUT_S = 10.0


def spare_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class InlineCaster:
    """Casts each sweep when it is submitted, in this process."""

    def __init__(self, mesh: Mesh, n_rays: int):
        from .lidar import StaticScene

        self.static = StaticScene(mesh)
        self._rays = np.empty((SLOTS, n_rays, 6), np.float32)
        self._out: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def rays_buffer(self, frame: int) -> np.ndarray:
        return self._rays[frame % SLOTS]

    def submit(self, frame: int) -> None:
        self._out[frame] = self.static.cast(self._rays[frame % SLOTS])

    def result(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        return self._out.pop(frame)

    def __enter__(self) -> InlineCaster:
        return self

    def __exit__(self, *exc) -> None:
        self._out.clear()


def _layout(n_rays: int, n_vertices: int, n_triangles: int) -> dict[str, tuple]:
    """The shared file's arrays: name -> (dtype, shape, byte offset), and "size"."""
    parts = {
        "rays": (np.float32, (SLOTS, n_rays, 6)),
        "t_hit": (np.float32, (SLOTS, n_rays)),
        "prim": (np.uint32, (SLOTS, n_rays)),
        "vertices": (np.float32, (n_vertices, 3)),
        "triangles": (np.uint32, (n_triangles, 3)),
    }
    out, offset = {}, 0
    for name, (dtype, shape) in parts.items():
        out[name] = (dtype, shape, offset)
        offset += int(np.prod(shape)) * np.dtype(dtype).itemsize
        offset = -(-offset // 64) * 64
    out["size"] = offset
    return out


def _arrays(path: str, layout: dict, mode: str) -> dict[str, np.ndarray]:
    buf = np.memmap(path, np.uint8, mode, shape=(layout["size"],))
    arrays = {k: v for k, v in layout.items() if k != "size"}
    return {
        name: np.ndarray(shape, dtype, buffer=buf, offset=offset)
        for name, (dtype, shape, offset) in arrays.items()
    }


def serve(path: str, n_rays: int, n_vertices: int, n_triangles: int) -> None:
    """The casting process (`python -m bevbuild.world.casting PATH N V T`): builds the scene
    from the shared file's mesh, says "r" on stdout, then for each slot byte read on stdin
    casts that slot's rays into its t_hit and primitive ids and writes the byte back."""
    import sys

    from ..executor import die_with_parent
    from .lidar import StaticScene

    die_with_parent(int(os.environ.get(PARENT_ENV, os.getppid())))
    a = _arrays(path, _layout(n_rays, n_vertices, n_triangles), "r+")
    # the same scene and cast as InlineCaster's; the labels stay with the caller
    none = np.zeros(0, np.uint32)
    static = StaticScene(Mesh(a["vertices"], a["triangles"], none.astype(np.uint16), none))
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    stdout.write(b"r")
    stdout.flush()
    while slot := stdin.read(1):
        k = slot[0]
        a["t_hit"][k], a["prim"][k] = static.cast(a["rays"][k])
        stdout.write(slot)
        stdout.flush()


SHARED_PREFIX = "bevbuild-cast-"  # + the creating pid + "-": the shared file's name
PARENT_ENV = "BEVBUILD_CAST_PARENT"


def sweep_shared_files(folder: str) -> None:
    """Remove the shared files of casting processes a SIGKILL ended during the child's
    start-up (the file is unlinked once both sides have it open): those whose creating pid
    no longer runs."""
    import glob

    from ..atomic import pid_runs

    for path in glob.glob(os.path.join(glob.escape(folder), f"{SHARED_PREFIX}*-*")):
        pid = os.path.basename(path)[len(SHARED_PREFIX) :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_runs(int(pid)):
            with contextlib.suppress(OSError):
                os.unlink(path)


class CastAhead:
    """Casts in a child process, one sweep ahead of the caller. The child is a fresh
    interpreter (`python -m bevbuild.world.casting`): nothing of the caller's main module is
    imported again, and Open3D's thread pool starts there. The rays, results and the mesh pass
    through a memory-mapped file, removed as soon as both sides have it open; the slot numbers
    through the child's stdin and stdout."""

    def __init__(self, mesh: Mesh, n_rays: int):
        self.mesh, self.n_rays = mesh, n_rays
        self._process: subprocess.Popen | None = None
        self._pending: list[int] = []

    def __enter__(self) -> CastAhead:
        import bevbuild

        v, t = len(self.mesh.vertices), len(self.mesh.triangles)
        layout = _layout(self.n_rays, v, t)
        folder = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
        sweep_shared_files(folder)
        fd, path = tempfile.mkstemp(prefix=f"{SHARED_PREFIX}{os.getpid()}-", dir=folder)
        try:
            os.ftruncate(fd, layout["size"])
            os.close(fd)
            self._a = _arrays(path, layout, "r+")
            self._a["vertices"][:] = self.mesh.vertices
            self._a["triangles"][:] = self.mesh.triangles
            env = dict(os.environ)
            # the child imports this very bevbuild, wherever the caller found it
            root = str(Path(bevbuild.__file__).resolve().parents[1])
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
            env[PARENT_ENV] = str(os.getpid())
            self._stderr = tempfile.TemporaryFile()
            self._process = subprocess.Popen(
                [sys.executable, "-m", "bevbuild.world.casting", path, str(self.n_rays),
                 str(v), str(t)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
                env=env,
            )  # fmt: skip
            self._expect(b"r")  # the child has the file open and its scene built
        except BaseException:
            self.__exit__(None, None, None)
            raise
        finally:
            os.unlink(path)
        return self

    def __exit__(self, *exc) -> None:
        proc, self._process = self._process, None
        if proc is None:
            return
        try:
            proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(JOIN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        self._stderr.close()

    def _expect(self, byte: bytes) -> None:
        if self._process.stdout.read(1) != byte:
            self._fail()

    def _fail(self):
        """Raise what ended the child: its last line on stderr, or its exit code."""
        self._process.wait()
        self._stderr.seek(0)
        lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        why = lines[-1] if lines else f"exit code {self._process.returncode}"
        raise BevbuildError(f"the ray-casting process failed: {why}")

    def rays_buffer(self, frame: int) -> np.ndarray:
        if len(self._pending) >= SLOTS:
            raise RuntimeError("two sweeps are already being cast")
        return self._a["rays"][frame % SLOTS]

    def submit(self, frame: int) -> None:
        self._pending.append(frame)
        try:
            self._process.stdin.write(bytes([frame % SLOTS]))
            self._process.stdin.flush()
        except OSError:  # BrokenPipeError: the child has gone
            self._fail()

    def result(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        if not self._pending or self._pending[0] != frame:
            raise RuntimeError(f"sweep {frame} is not the next one being cast")
        slot = frame % SLOTS
        self._expect(bytes([slot]))
        self._pending.pop(0)
        # copies: the slot is written again two sweeps on, and the caller changes t_hit
        return self._a["t_hit"][slot].copy(), self._a["prim"][slot].copy()


def caster(mesh: Mesh, n_rays: int, ahead: bool) -> InlineCaster | CastAhead:
    """`CastAhead` where asked (a spare core for it), else `InlineCaster`."""
    return CastAhead(mesh, n_rays) if ahead else InlineCaster(mesh, n_rays)


if __name__ == "__main__":
    _, _path, *_sizes = sys.argv
    serve(_path, *map(int, _sizes))
