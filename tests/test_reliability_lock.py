"""One writer per workspace, and outputs that cannot be written refused before the work."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w
from fixtures.bench import bench_make_workspace

from bevbuild import lock
from bevbuild.cli import main
from bevbuild.errors import BevbuildError

RECIPE = {
    "name": "lock-test",
    "splits": {"train": ["train-seq"], "urban": ["urban-seq"]},
    "thresholds": {"queries": ["road", "sidewalk"]},
}


@pytest.fixture
def ws(tmp_path):
    return bench_make_workspace(tmp_path / "ws", train=4, evaluation=2, grid=16)


@pytest.fixture
def recipe(tmp_path):
    path = tmp_path / "recipe.toml"
    path.write_text(tomli_w.dumps(RECIPE))
    return str(path)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def _holder(root: Path) -> subprocess.Popen:
    """Another process that takes the workspace lock and keeps it until killed."""
    code = (
        "import sys, time; from bevbuild.lock import acquire; acquire(sys.argv[1]);"
        " print('held', flush=True); time.sleep(120)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(root)], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"held"
    return proc


def test_a_second_writer_is_refused_and_readers_are_not(ws, recipe, capsys):
    holder = _holder(ws.root)
    try:
        for command in (["fit-thresholds"], ["accumulate"], ["run", "--until", "thresholds"]):
            assert main(["-w", str(ws.root), "-p", recipe, *command]) == 2
            assert f"workspace is in use by PID {holder.pid}" in _one_line_error(capsys)
        assert not ws.thresholds.exists()
        # A stage that only reads takes no lock.
        assert main(["validate", str(ws.dataset("urban"))]) == 0
        capsys.readouterr()
    finally:
        holder.kill()
        holder.wait()
    # SIGKILL left the lock file behind; its flock died with its process.
    held = json.loads((ws.root / lock.LOCK_NAME).read_text())
    assert held["pid"] == holder.pid
    assert main(["-w", str(ws.root), "-p", recipe, "fit-thresholds"]) == 0
    assert ws.thresholds.is_file()
    assert not (ws.root / lock.LOCK_NAME).exists()  # released when the command ended


def test_the_stale_lock_rule(tmp_path):
    """Only a held flock counts: a lock file left behind is taken, whatever it names; a held
    one is refused naming its writer, or `another process` while that writer writes it."""
    import fcntl
    import socket

    root = tmp_path / "ws"
    root.mkdir()
    path = root / lock.LOCK_NAME
    me = socket.gethostname()
    parent = os.getppid()  # a live process that holds no lock

    def held_by(text: str) -> int:
        path.write_text(text)
        fd = os.open(path, os.O_RDWR)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd

    path.write_text(json.dumps({"pid": parent, "host": me, "command": "bevbuild run"}))
    taken = lock.acquire(root)  # left behind: its writer's flock is gone
    assert json.loads(path.read_text())["pid"] == os.getpid()
    lock.release(taken)
    assert not path.exists()
    fd = held_by(json.dumps({"pid": parent, "host": "another-host", "command": "bevbuild run"}))
    with pytest.raises(BevbuildError, match=f"in use by PID {parent} on another-host"):
        lock.acquire(root)
    os.close(fd)
    fd = held_by("{")  # half-written by a writer that is just starting: in use
    with pytest.raises(BevbuildError, match="in use by another process"):
        lock.acquire(root)
    os.close(fd)  # ... until that writer is gone
    lock.release(lock.acquire(root))
    assert not path.exists()


def test_two_concurrent_writers_one_wins(tmp_path):
    """Both race for the lock; exactly one gets it, the other gets the one-line refusal."""
    root = tmp_path / "ws"
    code = (
        "import sys, time; from bevbuild.lock import acquire; from bevbuild.errors import"
        " BevbuildError\ntry:\n    acquire(sys.argv[1]); print('got', flush=True);"
        " time.sleep(3)\nexcept BevbuildError as e:\n    print('refused', e, flush=True)"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(root)], stdout=subprocess.PIPE)
        for _ in range(2)
    ]
    outs = sorted(p.communicate(timeout=120)[0].decode().split()[0] for p in procs)
    assert outs == ["got", "refused"]


# ---- write failures, before the work ---------------------------------------------------------


def test_a_workspace_that_is_a_file_is_one_line_error(tmp_path, recipe, capsys):
    path = tmp_path / "ws"
    path.write_text("not a folder")
    for command in (["generate-world", "-q"], ["fit-thresholds"], ["train", "-q"]):
        assert main(["-w", str(path), "-p", recipe, *command]) == 2
        assert "the workspace is not a directory" in _one_line_error(capsys)
    assert path.read_text() == "not a folder"


@pytest.mark.parametrize(
    ("command", "blocked"),
    [
        (["accumulate"], "bev"),
        (["generate-world", "-q"], "logs"),
        (["fit-thresholds"], "figures"),
        (["train", "-q"], "models"),
        (["benchmark"], "reports"),
        (["run"], "bev"),
    ],
)
def test_an_output_folder_that_is_a_file_fails_before_the_work(
    ws, recipe, capsys, command, blocked
):
    target = ws.root / blocked
    if target.is_dir():
        shutil.rmtree(target)
    target.write_text("in the way")
    assert main(["-w", str(ws.root), "-p", recipe, *command]) == 2
    err = _one_line_error(capsys)
    assert "is a file, not a folder" in err and f"{blocked}" in err
    assert not ws.thresholds.exists()  # fit-thresholds did not fit first and fail after
    assert target.read_text() == "in the way"


def test_show_into_a_figures_file_or_onto_a_folder_is_one_line_error(ws, recipe, capsys):
    """show takes no lock but writes a PNG: a `figures` that is a file, or --out naming a
    folder, is one line (it was a FileExistsError traceback)."""
    (ws.root / "figures").write_text("in the way")
    assert main(["-w", str(ws.root), "-p", recipe, "show", str(ws.dataset("urban"))]) == 2
    assert "figures: cannot write here: the output folder is a file" in _one_line_error(capsys)
    folder = ws.root / "pngs"
    folder.mkdir()
    args = ["-w", str(ws.root), "show", str(ws.dataset("urban")), "-o", str(folder)]
    assert main(args) == 2
    assert "pngs: is a folder; give the PNG's path" in _one_line_error(capsys)
    assert list(folder.iterdir()) == []


def _read_only_run(root: Path, args: list[str]) -> subprocess.CompletedProcess:
    """`bevbuild ARGS` with `root` on a read-only file system. As root (for whom permission
    bits do not apply) the folder is bind-mounted read-only in a private mount namespace, so
    writes fail with EROFS as on a read-only disk; otherwise its mode is made r-x."""
    cli = [sys.executable, "-m", "bevbuild.cli", *args]
    if os.geteuid() != 0:
        root.chmod(0o555)
        try:
            return subprocess.run(cli, capture_output=True, text=True, timeout=300)
        finally:
            root.chmod(0o755)
    if shutil.which("unshare") is None:
        pytest.skip("running as root without unshare: cannot make a read-only folder")
    script = 'mount --bind "$1" "$1" && mount -o remount,ro,bind "$1" && shift && exec "$@"'
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", script, "sh", str(root), "true"], capture_output=True
    )
    if probe.returncode != 0:
        pytest.skip(f"no private mount namespace here ({probe.stderr.decode().strip()})")
    return subprocess.run(
        ["unshare", "-m", "sh", "-c", script, "sh", str(root), *cli],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_read_only_workspace_fails_at_once_in_one_line(ws, recipe):
    before = sorted(p.name for p in ws.root.iterdir())
    done = _read_only_run(ws.root, ["-w", str(ws.root), "-p", recipe, "fit-thresholds"])
    err = done.stderr.strip()
    assert done.returncode == 2, err
    assert len(err.splitlines()) == 1 and "the workspace is not writable" in err
    assert sorted(p.name for p in ws.root.iterdir()) == before
    # A read-only workspace can still be read.
    done = _read_only_run(ws.root, ["validate", str(ws.dataset("urban"))])
    assert done.returncode == 0, done.stderr


def test_run_on_imported_logs_of_a_read_only_disk(ws, recipe):
    """Imported logs may sit on a read-only disk: `run` does not need logs/ writable when it
    generates no world (and still refuses a workspace it cannot write)."""
    (ws.logs / "train-seq").mkdir(parents=True)
    (ws.logs / "train-seq" / "meta.json").write_text("{}")  # an imported sequence's marker
    args = ["-w", str(ws.root), "-p", recipe, "run", "--from", "thresholds", "--until"]
    done = _read_only_run(ws.logs, [*args, "thresholds"])
    assert done.returncode == 0, done.stderr
    assert ws.thresholds.is_file()


def test_check_writable_probes_and_leaves_nothing(tmp_path):
    lock.check_writable(tmp_path / "a" / "b", tmp_path)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "f").write_text("x")
    with pytest.raises(BevbuildError, match="inside a file"):
        lock.check_writable(tmp_path / "f" / "sub")


def test_ctrl_c_releases_the_lock(ws, recipe, capsys, monkeypatch):
    import bevbuild.thresholds.stage as th

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(th, "write_histograms", interrupt)
    assert main(["-w", str(ws.root), "-p", recipe, "fit-thresholds"]) == 130
    assert not (ws.root / lock.LOCK_NAME).exists()
