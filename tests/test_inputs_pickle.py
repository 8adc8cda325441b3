"""No workspace file can run code: accumulate's partial results are npz trees read without
pickle (a planted pickle is never executed), and the package holds no unsafe loader."""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from fixtures.inputs import INPUTS_SEQUENCE, inputs_workspace

from bevbuild.cli import main
from bevbuild.npz_tree import NotATree, read_tree, write_tree

PACKAGE = Path(__file__).resolve().parents[1] / "bevbuild"


class _Payload:
    """Unpickling this runs a shell command that creates `marker`."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_planted_pickle_never_runs(inputs_log, tmp_path, capsys):
    ws, _, recipe = inputs_workspace(tmp_path, inputs_log)
    marker = tmp_path / "pwned"
    odometry = ws / "bev" / ".partial" / "odometry"
    odometry.mkdir(parents=True)
    blob = pickle.dumps({"key": "x", "result": _Payload(marker)})
    for name in (f"{INPUTS_SEQUENCE}.pkl", f"{INPUTS_SEQUENCE}.npz"):  # old name and new
        (odometry / name).write_bytes(blob)

    assert main(["-w", str(ws), "-p", str(recipe), "accumulate"]) == 0
    assert not marker.exists()
    assert (ws / "bev" / "eval.zarr").is_dir()
    assert not (ws / "bev" / ".partial").exists()  # the planted files went with the rest


def test_partial_odometry_is_kept_as_plain_arrays_and_resumed(inputs_log, tmp_path):
    # an interrupted run's phase-1 result comes back equal, type for type, and is used
    from dataclasses import replace

    from bevbuild.accumulate.odometry import OdometryJob
    from bevbuild.accumulate.resume import Partial, digest
    from bevbuild.accumulate.work import odometry_task
    from bevbuild.taxonomy import Taxonomy

    ws, log, _ = inputs_workspace(tmp_path, inputs_log)
    tax = Taxonomy.load("carla")
    job = OdometryJob(
        name=INPUTS_SEQUENCE,
        log=str(log),
        method="kiss-icp",
        threads=1,
        deskew=None,
        num_classes=len(tax),
        taxonomy="carla",
        embeddings=None,
        filter_dynamic=True,
        max_per_class=1000,
        seed=0,
    )
    result = odometry_task(job)
    partial = Partial(ws / "bev")
    partial.save_odometry(job, result)
    (saved,) = (ws / "bev" / ".partial" / "odometry").iterdir()
    assert saved.suffix == ".npz"
    with np.load(saved, allow_pickle=False) as members:  # loads without pickle
        assert all(members[k].dtype != object for k in members.files)
    done, todo = partial.odometry([job])
    assert todo == [] and digest(done[INPUTS_SEQUENCE]) == digest(result)
    np.testing.assert_array_equal(done[INPUTS_SEQUENCE]["estimate"], result["estimate"])
    # another job (another seed) does not take it
    done, todo = partial.odometry([replace(job, seed=1)])
    assert done == {} and len(todo) == 1


def test_npz_tree_round_trip_and_refusals(tmp_path):
    value = {
        "a": np.arange(5, dtype=np.int32),
        "f": np.float64(0.1),
        "g": 0.1,
        "n": None,
        "nested": [{"b": np.bool_(True)}, "text", 3],
    }
    path = tmp_path / "t.npz"
    write_tree(path, value)
    back = read_tree(path)
    assert type(back["f"]) is np.float64 and type(back["g"]) is float and back["n"] is None
    assert back["a"].dtype == np.int32 and back["a"].tolist() == [0, 1, 2, 3, 4]
    assert back["nested"][0]["b"] is np.True_ and back["nested"][1:] == ["text", 3]
    with pytest.raises(TypeError):
        write_tree(tmp_path / "o.npz", {"x": np.array([object()])})
    for name, data in {"pickle": pickle.dumps(value), "garbage": b"PK\x03\x04junk"}.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(NotATree):
            read_tree(tmp_path / name)
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(NotATree):
        read_tree(tmp_path / "foreign.npz")


UNSAFE = {
    "pickle.load": r"\bpickle\.loads?\(",
    "allow_pickle=True": r"allow_pickle\s*=\s*True",
    "weights_only=False": r"weights_only\s*=\s*False",
    "eval(": r"(?<![\w.])eval\(",
    "exec(": r"(?<![\w.])exec\(",
}


@pytest.mark.parametrize("what", list(UNSAFE))
def test_the_package_has_no_unsafe_loader(what):
    pattern = re.compile(UNSAFE[what])
    hits = [
        f"{path.relative_to(PACKAGE.parent)}:{n}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), start=1)
        if pattern.search(line)
    ]
    assert not hits, hits


def test_the_unsafe_patterns_match_what_they_guard():
    # the grep above can fail: each pattern matches the call it forbids, not a method `.eval()`
    samples = {
        "pickle.load": "x = pickle.loads(blob)",
        "allow_pickle=True": "np.load(p, allow_pickle=True)",
        "weights_only=False": "torch.load(p, weights_only=False)",
        "eval(": "y = eval(text)",
        "exec(": "exec(code)",
    }
    for what, line in samples.items():
        assert re.search(UNSAFE[what], line), what
    assert not re.search(UNSAFE["eval("], "model.eval()")
