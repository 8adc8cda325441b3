"""Processes killed at the worst moment (docs/reliability.md, "Interruptions"): the model
replaced by a swap that never leaves no model, the temporary folders a SIGKILL leaves swept
by the next run, with real processes and real signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

# A child that replaces models/hvae with the staged models/.hvae.partial and is SIGKILLed
# right after its `step`-th file-system rename (a power cut between two system calls).
KILLED_REPLACE = textwrap.dedent(
    """
    import os, signal, sys
    from pathlib import Path
    import bevbuild.atomic as atomic

    step, models = int(sys.argv[1]), Path(sys.argv[2])
    count = [0]

    def killing(call):
        def wrapped(*args, **kwargs):
            result = call(*args, **kwargs)
            count[0] += 1
            if count[0] == step:
                os.kill(os.getpid(), signal.SIGKILL)
            return result
        return wrapped

    os.rename = killing(os.rename)
    os.replace = killing(os.replace)
    atomic._exchange = killing(atomic._exchange)
    atomic.replace_dir(models / ".hvae.partial", models / "hvae")
    print("done", count[0])
    """
)


def _model(folder: Path, weights: str) -> None:
    folder.mkdir(parents=True)
    (folder / "model.json").write_text('{"name": "hvae"}')
    (folder / "checkpoint.pt").write_text(weights)


@pytest.mark.parametrize("step", [1, 2, 3])
def test_a_model_replaced_is_never_missing_whenever_the_process_dies(tmp_path, step):
    """SIGKILL after each rename `replace_dir` makes: models/hvae is whole, the old or the
    new model (two renames left no models/hvae after the first); the next replacement
    sweeps what the dead process left aside."""
    from bevbuild.atomic import replace_dir

    models = tmp_path / "models"
    _model(models / "hvae", "old weights")
    _model(models / ".hvae.partial", "new weights")
    done = subprocess.run([sys.executable, "-c", KILLED_REPLACE, str(step), str(models)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    killed = done.returncode == -signal.SIGKILL
    assert killed or (done.returncode == 0 and done.stdout.startswith("done")), done.stderr
    weights = (models / "hvae" / "checkpoint.pt").read_text()
    assert weights in ("old weights", "new weights")
    assert (models / "hvae" / "model.json").is_file()
    if not killed:
        assert weights == "new weights" and sorted(os.listdir(models)) == ["hvae"]
    # the next run's replacement sweeps the dead process's leftovers
    _model(models / ".hvae.next", "next weights")
    replace_dir(models / ".hvae.next", models / "hvae")
    assert (models / "hvae" / "checkpoint.pt").read_text() == "next weights"
    assert sorted(p.name for p in models.iterdir() if ".tmp-" in p.name) == []


def test_stale_temporary_folders_are_swept_and_a_live_writers_kept(tmp_path):
    """reports/.<name>.tmp-<pid>-* of a process that no longer runs is removed by the next
    write of that report; one of a running process (another writer) stays."""
    from bevbuild.atomic import atomic_dir

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        reports = tmp_path / "reports"
        stale = reports / f".hvae.tmp-{dead.pid}-0123abcd"
        running = reports / f".hvae.tmp-{live.pid}-4567cdef"
        other = reports / f".nearest.tmp-{dead.pid}-89abcdef"  # another report's: not ours
        for folder in (stale, running, other):
            folder.mkdir(parents=True)
            (folder / "results.json").write_text("{}")
        with atomic_dir(reports / "hvae") as tmp:
            (tmp / "results.json").write_text('{"new": true}')
        assert not stale.exists() and running.is_dir() and other.is_dir()
        assert (reports / "hvae" / "results.json").read_text() == '{"new": true}'
    finally:
        live.kill()
        live.wait()


# ---- the workspace lock ------------------------------------------------------------------


@pytest.mark.parametrize("pid", [0, -1, 10**20, 1e20, "4242", True])
def test_a_lock_of_a_pid_no_process_can_have_is_stale(tmp_path, pid):
    """A lock file left behind holds no flock, whatever pid it names (0 and -1, which
    kill(0) and kill(-1) would find alive, 10**20, which overflows): it is taken over."""
    import json
    import socket

    from bevbuild import lock

    root = tmp_path / "ws"
    root.mkdir()
    path = root / lock.LOCK_NAME
    path.write_text(json.dumps({"pid": pid, "host": socket.gethostname(), "command": "x"}))
    taken = lock.acquire(root)
    assert json.loads(path.read_text())["pid"] == os.getpid()
    lock.release(taken)
    assert not path.exists()


def test_an_empty_lock_is_held_only_while_its_writer_holds_it(tmp_path):
    """A 0-byte lock is held while a writer holds its flock (between taking it and writing
    its name); one left behind by a crash is taken at once."""
    import fcntl

    from bevbuild import lock
    from bevbuild.errors import BevbuildError

    root = tmp_path / "ws"
    root.mkdir()
    path = root / lock.LOCK_NAME
    path.write_bytes(b"")
    fd = os.open(path, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a writer before its write
    with pytest.raises(BevbuildError, match="in use by another process"):
        lock.acquire(root)
    os.close(fd)  # ... or one a crash left behind
    lock.release(lock.acquire(root))
    assert not path.exists()


def _on_a_full_disk(
    folder: Path,
    args: list[str],
    workspace: Path | None = None,
    size: str = "64k",
    free_pages: int = 0,
) -> subprocess.CompletedProcess:
    """`bevbuild ARGS` with `folder` a tmpfs of `size` in a private mount namespace, holding
    `workspace` copied to folder/ws (else an empty ws) and filled but for `free_pages` 4 KB
    pages; its stdout ends with the listing of ws: what a full disk leaves."""
    import shutil

    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("a full disk is made as root in a private mount namespace")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no private mount namespace here ({probe.stderr.decode().strip()})")
    place = 'cp -a "$2" "$1/ws"' if workspace is not None else 'mkdir "$1/ws"'
    script = (
        f'mount -t tmpfs -o size={size} tmpfs "$1" && {place} && i=0 &&'
        ' while dd if=/dev/zero of="$1/fill$i" bs=4k count=1 2>/dev/null; do i=$((i+1)); done;'
        + "".join(f' rm -f "$1/fill{k}";' for k in range(free_pages))
        + ' d="$1"; shift 2; "$@"; rc=$?; echo "left: $(ls -A "$d/ws")"; exit $rc'
    )
    cli = [sys.executable, "-m", "bevbuild.cli", *args]
    done = subprocess.run(
        ["unshare", "-m", "sh", "-c", script, "sh", str(folder), str(workspace or ""), *cli],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if "mount:" in done.stderr:
        pytest.skip(f"no tmpfs here ({done.stderr.strip()})")
    return done


def test_a_full_disk_on_the_lock_write_is_one_line_and_leaves_no_lock(tmp_path):
    """The lock file's create succeeds on a full disk and its write fails: one line, and
    no 0-byte lock is left behind."""
    disk = tmp_path / "disk"
    disk.mkdir()
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "full"\n')
    done = _on_a_full_disk(disk, ["-w", str(disk / "ws"), "-p", str(recipe), "generate-world"])
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip() == (
        f"error: {disk / 'ws' / '.bevbuild.lock'}: cannot write the workspace lock (No space"
        " left on device); free some space"
    )
    assert done.stdout.strip().splitlines()[-1] == "left:"


# ---- orphans -----------------------------------------------------------------------------


def _children() -> dict[int, int]:
    """{pid: parent pid} of every process this machine runs (Linux /proc), zombies left out."""
    out = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                out[int(entry)] = int(fields[1])
    return out


def _descendants(pid: int) -> set[int]:
    table, found, todo = _children(), set(), [pid]
    while todo:
        parent = todo.pop()
        kids = {p for p, pp in table.items() if pp == parent} - found
        found |= kids
        todo += kids
    return found


def test_pool_workers_die_with_a_killed_generate_world(tmp_path):
    """SIGKILL of generate-world while two long sequences are generated on a pool: its spawn
    workers (and the progress manager) ran on under PID 1, published the logs without the
    lock and never exited; now they end with it."""
    import time

    import tomli_w

    recipe = tmp_path / "r.toml"
    recipe.write_text(tomli_w.dumps({
        "name": "orphans", "splits": {"train": ["w-a", "w-b"]},
        "world": {"sensor": {"channels": 16, "azimuth_steps": 256}, "workers": 2,
                  "sequences": [{"name": f"w-{k}", "scenario": "town", "seed": seed,
                                 "frames": 20000} for k, seed in (("a", 1), ("b", 2))]},
    }))  # fmt: skip
    ws = tmp_path / "ws"
    cli = [sys.executable, "-m", "bevbuild.cli", "-w", str(ws), "-p", str(recipe)]
    proc = subprocess.Popen([*cli, "generate-world", "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            writing = list((ws / "logs").glob(".w-?.tmp-*/*")) if ws.exists() else []
            workers = _descendants(proc.pid)
            if writing and len(workers) >= 3:  # two workers and the manager, a log started
                break
            time.sleep(0.2)
        assert proc.poll() is None and len(workers) >= 3, (workers, proc.poll())
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and workers & set(_children()):
            time.sleep(0.2)
        left = workers & set(_children())
        assert not left, [Path(f"/proc/{p}/cmdline").read_bytes()[:120] for p in left]
        assert not (ws / "logs" / "w-a").exists() and not (ws / "logs" / "w-b").exists()
    finally:
        for pid in workers & set(_children()):
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_shared_file_of_a_killed_cast_start_up_is_swept(tmp_path):
    """A SIGKILL during the cast-ahead child's start-up left /dev/shm/bevbuild-cast-* (the
    rays, results and mesh of a sweep: megabytes of RAM) that no rerun removed."""
    from bevbuild.recipe import SensorConfig, SequenceSpec
    from bevbuild.world import generate_sequence

    folder = Path("/dev/shm")
    if not folder.is_dir():
        pytest.skip("no /dev/shm")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = folder / f"bevbuild-cast-{dead.pid}-k1ll3d00"
        running = folder / f"bevbuild-cast-{live.pid}-l1ve0000"
        for path in (stale, running):
            path.write_bytes(b"\0" * 4096)
        spec = SequenceSpec(name="s", scenario="town", seed=1, frames=2)
        sensor = SensorConfig(channels=8, azimuth_steps=64)
        generate_sequence(spec, sensor, tmp_path / "s", cast_ahead=True)
        assert not stale.exists() and running.exists()
    finally:
        live.kill()
        live.wait()
        for path in folder.glob("bevbuild-cast-*-l1ve0000"):
            path.unlink()
        for path in folder.glob("bevbuild-cast-*-k1ll3d00"):
            path.unlink()


def test_the_cast_child_dying_is_one_line(tmp_path):
    """The cast-ahead child killed mid-sequence: one line and exit 2, not a traceback."""
    import time

    import tomli_w

    recipe = tmp_path / "r.toml"
    recipe.write_text(tomli_w.dumps({
        "name": "cast", "splits": {"train": ["w-a"]},
        "world": {"sensor": {"channels": 16, "azimuth_steps": 256},
                  "sequences": [{"name": "w-a", "scenario": "town", "seed": 1,
                                 "frames": 20000}]},
    }))  # fmt: skip
    code = (
        "import sys; import bevbuild.world.casting as c; c.spare_cores = lambda: 8;"
        " from bevbuild.cli import main; sys.exit(main(sys.argv[1:]))"
    )  # (a cast-ahead child even on a machine of two cores)
    args = ["-w", str(tmp_path / "ws"), "-p", str(recipe), "generate-world", "-q"]
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)  # fmt: skip
    try:
        deadline, child = time.monotonic() + 120, None
        while time.monotonic() < deadline and proc.poll() is None and child is None:
            for pid in _descendants(proc.pid):
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if b"bevbuild.world.casting" in f.read():
                        child = pid
            time.sleep(0.2)
        assert child is not None, proc.stderr.read()[-2000:]
        time.sleep(1.0)  # casting sweeps
        os.kill(child, signal.SIGKILL)
        err = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2 and "Traceback" not in err, err[-2000:]
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("error: the ray-casting process failed: "), err


@pytest.mark.parametrize("command", ["fit-thresholds", "benchmark"])
def test_a_full_disk_in_a_stage_names_the_output_in_one_line(tmp_path, command):
    """fit-thresholds and benchmark computed everything, then a full disk gave a traceback;
    now one line naming what it was writing and the space, and no temporary folder is left."""
    import tomli_w
    from fixtures.bench import bench_make_workspace, bench_recipe

    from bevbuild.thresholds import fit_thresholds

    src = bench_make_workspace(tmp_path / "src", train=4, evaluation=2, grid=16)
    recipe = tmp_path / "r.toml"
    data = {"name": "full", "splits": {"train": ["train-seq"], "urban": ["urban-seq"]}}
    data["benchmark"] = {"samples": 2, "figures": 1, "predictor": "present"}
    recipe.write_text(tomli_w.dumps(data))
    if command == "benchmark":
        fit_thresholds(src, bench_recipe(), progress=False)
    disk = tmp_path / "disk"
    disk.mkdir()
    # the workspace on a tmpfs filled but for two pages (the lock takes one)
    args = ["-w", str(disk / "ws"), "-p", str(recipe), command, "-q"]
    done = _on_a_full_disk(disk, args, workspace=src.root, size="4m", free_pages=2)
    err = done.stderr.strip()
    assert done.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith(f"error: {disk / 'ws'}") and "no space left on the device (" in err
    assert "free); free some space and rerun" in err
    left = done.stdout.strip().splitlines()[-1]
    assert ".tmp-" not in left and ".bevbuild.lock" not in left, left


def test_a_full_disk_in_accumulate_is_one_line(tmp_path, inputs_log):
    """accumulate's staged rows (zarr, outside bevbuild/atomic.py) on a full disk: zarr's
    OSError was a traceback; the CLI names the workspace (zarr's error names no file)."""
    from fixtures.inputs import inputs_workspace

    ws, _, recipe = inputs_workspace(tmp_path, inputs_log)
    disk = tmp_path / "disk"
    disk.mkdir()
    args = ["-w", str(disk / "ws"), "-p", str(recipe), "accumulate", "-q"]
    done = _on_a_full_disk(disk, args, workspace=ws, size="8m", free_pages=3)
    err = done.stderr.strip()
    assert done.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith(f"error: {disk / 'ws'}") and "no space left on the device (" in err
