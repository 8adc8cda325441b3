"""The executors give the same results as a plain loop, locally and on a local Ray; a failing
unit does not stop the others; progress reaches this process from a pool."""

from __future__ import annotations

import os

import pytest

from bevbuild.errors import BevbuildError
from bevbuild.executor import run_units


def _square(x: int) -> int:
    return x * x


def _square_unless_two(x: int) -> int:
    if x == 2:
        raise ValueError("two")
    return x * x


def _report_twice(unit) -> str:
    channel, key = unit
    channel.put((key, 1))
    channel.put((key, 2))
    return key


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


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_unit_does_not_stop_the_others(workers):
    got = {}
    with pytest.raises(ValueError, match="two"):
        for i, result in run_units(_square_unless_two, [1, 2, 3], workers=workers):
            got[i] = result
    assert got == {0: 1, 2: 9}


def test_on_ray_a_failing_unit_raises_its_own_one_line_error_after_the_others():
    ray = pytest.importorskip("ray")
    from bevbuild.recipe import load_recipe

    got = {}
    with pytest.raises(BevbuildError) as info:
        names = ["quickstart", "no-such-recipe", "quickstart"]
        for i, recipe in run_units(load_recipe, names, executor="ray", workers=2):
            got[i] = recipe.name
    assert got == {0: "quickstart", 2: "quickstart"}
    assert type(info.value) is BevbuildError  # not Ray's wrapper, whose text is a traceback
    assert str(info.value).startswith("no-such-recipe: ") and "\n" not in str(info.value)
    assert not ray.is_initialized()


@pytest.mark.parametrize("address", ["127.0.0.1:1", "no-port", "ray://127.0.0.1:1"])
def test_an_unreachable_ray_address_fails_fast(address):
    pytest.importorskip("ray")
    with pytest.raises(BevbuildError) as info:
        list(run_units(_square, [1], executor="ray", ray_address=address))
    assert str(info.value).startswith(f"{address}: ") and "\n" not in str(info.value)


def test_pool_units_report_progress_to_this_process():
    from bevbuild.executor import progress_channel

    seen = []
    with progress_channel(
        lambda key, n: seen.append((key, n)), executor="local", workers=2, units=2
    ) as channel:
        got = dict(run_units(_report_twice, [(channel, "a"), (channel, "b")], workers=2))
    assert got == {0: "a", 1: "b"}
    assert sorted(seen) == [("a", 1), ("a", 2), ("b", 1), ("b", 2)]
    with progress_channel(print, executor="ray", workers=2, units=2) as channel:
        assert channel is None  # a remote task cannot reach this process


def _frames(job: int, report) -> int:
    """A job of `job` frames that reports each one."""
    for _ in range(job):
        if report is not None:
            report(1)
    return job * 10


@pytest.mark.parametrize("workers", [1, 2])
def test_run_jobs_reports_each_jobs_progress_by_index(workers):
    from bevbuild.executor import run_jobs

    seen: dict[int, int] = {}

    def on_progress(index: int, n: int) -> None:
        seen[index] = seen.get(index, 0) + n

    got = dict(
        run_jobs(_frames, [2, 3], names=["a", "b"], workers=workers, on_progress=on_progress)
    )
    assert got == {0: 20, 1: 30}
    assert seen == {0: 2, 1: 3}
    assert dict(run_jobs(_frames, [1, 4], names=["a", "b"], workers=workers)) == {0: 10, 1: 40}


def _blas_threads(job, report) -> str | None:
    import os

    return os.environ.get("OMP_NUM_THREADS")


def test_run_jobs_sets_one_blas_thread_for_a_pool_only_when_asked(monkeypatch):
    from bevbuild.executor import run_jobs

    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    jobs, names = [0, 1], ["a", "b"]
    assert set(dict(run_jobs(_blas_threads, jobs, names=names, workers=2)).values()) == {"7"}
    got = dict(run_jobs(_blas_threads, jobs, names=names, workers=2, single_thread_blas=True))
    assert set(got.values()) == {"1"}
    assert os.environ["OMP_NUM_THREADS"] == "7"  # restored in this process
