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
