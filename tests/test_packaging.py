"""Packaging: pyproject.toml declares compatible ranges, constraints.txt the exact set `make`
and CI install. The locked set must satisfy every range and be closed (every requirement of a
locked distribution is itself locked), so `pip install -c constraints.txt` reproduces it."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def read_lock(path: Path = ROOT / "constraints.txt") -> dict[str, Version]:
    """{canonical name: exact version} of a constraints file of `name==version` lines."""
    locked: dict[str, Version] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"{path.name}:{number}: {line!r} is not name==version"
        key = canonicalize_name(name)
        assert key not in locked, f"{path.name}:{number}: {name} locked twice"
        locked[key] = Version(version)
    return locked


def declared() -> dict[str, list[Requirement]]:
    """pyproject.toml's requirements: {"": dependencies, extra: its list}."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    out = {"": [Requirement(r) for r in project["dependencies"]]}
    for extra, reqs in project.get("optional-dependencies", {}).items():
        out[extra] = [Requirement(r) for r in reqs]
    return out


def unsatisfied(requirements: dict[str, list[Requirement]], locked: dict[str, Version]):
    """One line per declared requirement the locked set lacks or holds outside its range."""
    problems = []
    for extra, reqs in requirements.items():
        for req in reqs:
            if req.marker is not None and not req.marker.evaluate({"extra": extra}):
                continue
            version = locked.get(canonicalize_name(req.name))
            if version is None:
                problems.append(f"{req} ({extra or 'dependencies'}) is not locked")
            elif not req.specifier.contains(version, prereleases=True):
                problems.append(f"{req} ({extra or 'dependencies'}): locked {version}")
    return problems


def test_declared_ranges_not_pins():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11"
    for extra, reqs in declared().items():
        for req in reqs:
            pins = [s for s in req.specifier if s.operator in ("==", "===")]
            assert not pins, f"{req} ({extra or 'dependencies'}) is pinned: declare a range"
            assert req.specifier, f"{req} has no lower bound"


def test_lock_satisfies_declared_ranges():
    assert unsatisfied(declared(), read_lock()) == []


def test_lock_keeps_the_cpu_torch():
    """A range resolved on its own would fetch a multi-GB CUDA build: torch stays 2.13.0."""
    assert read_lock()["torch"] == Version("2.13.0")


def test_a_range_outside_the_lock_is_reported(tmp_path):
    lock = tmp_path / "constraints.txt"
    lock.write_text("# header\nnumpy==1.26.4\nzarr==3.1.6\n")
    reqs = {"": [Requirement("numpy>=2.0"), Requirement("zarr>=3.1"), Requirement("scipy>=1")]}
    assert unsatisfied(reqs, read_lock(lock)) == [
        "numpy>=2.0 (dependencies): locked 1.26.4",
        "scipy>=1 (dependencies) is not locked",
    ]


def test_lock_is_closed_over_requirements():
    """Every requirement of an installed, locked distribution is locked too, so installing
    from the lock leaves nothing for pip to resolve freely (it is how the demo reproduces)."""
    locked = read_lock()
    missing = []
    for dist in importlib.metadata.distributions():
        name = canonicalize_name(dist.metadata["Name"])
        if name not in locked or dist.version.split("+")[0] != str(locked[name]):
            continue  # not the locked distribution (another environment): nothing to say
        for text in dist.requires or []:
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate({"extra": ""}):
                continue
            if canonicalize_name(req.name) not in locked:
                missing.append(f"{name} requires {req}")
    assert missing == []
