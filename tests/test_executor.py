"""The executors give the same results as a plain loop, locally and on a local Ray."""

from __future__ import annotations

import pytest

from bevbuild.errors import BevbuildError
from bevbuild.executor import run_units


def _square(x: int) -> int:
    return x * x


@pytest.mark.parametrize("workers", [1, 2])
def test_local_matches_loop(workers):
    got = dict(run_units(_square, [1, 2, 3], executor="local", workers=workers))
    assert got == {0: 1, 1: 4, 2: 9}


def test_ray_matches_loop():
    pytest.importorskip("ray")
    # Ray workers import the function by module, so use one of the package's own.
    from bevbuild.taxonomy import normalise_term

    terms = ["Side Walk", "road-marking", "static"]
    got = dict(run_units(normalise_term, terms, executor="ray", workers=2))
    assert got == {i: normalise_term(t) for i, t in enumerate(terms)}


def test_unknown_executor():
    with pytest.raises(BevbuildError, match="unknown executor"):
        list(run_units(_square, [1], executor="dask"))
