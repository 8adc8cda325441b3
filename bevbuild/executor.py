"""Run independent units of work (one sequence each) locally or on a Ray cluster.

`local` runs in this process when workers == 1, else in a process pool of `workers`; `ray` runs
each unit as a Ray task (a local Ray of `workers` CPUs, or the cluster at `ray_address`). The
function and its arguments must be picklable (a module-level function). Results come back as
units complete, tagged with their index, so callers can report progress and write each unit's
output completely before moving on.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Literal

from .errors import BevbuildError

Executor = Literal["local", "ray"]


def run_units(
    fn: Callable[..., Any],
    units: Sequence[Any],
    *,
    executor: Executor = "local",
    workers: int = 1,
    ray_address: str | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield (index, fn(unit)) for every unit, in completion order."""
    if executor == "local":
        yield from _local(fn, units, workers)
    elif executor == "ray":
        yield from _ray(fn, units, workers, ray_address)
    else:
        raise BevbuildError(f"unknown executor {executor!r} (local, ray)")


def _local(fn, units, workers) -> Iterator[tuple[int, Any]]:
    if workers <= 1 or len(units) <= 1:
        for i, unit in enumerate(units):
            yield i, fn(unit)
        return
    # spawn: the parent may hold threads (progress bars, torch) that fork would copy badly.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=ctx) as pool:
        pending = {pool.submit(fn, unit): i for i, unit in enumerate(units)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut.result()


def _ray(fn, units, workers, address) -> Iterator[tuple[int, Any]]:
    try:
        import ray
    except ImportError:
        raise BevbuildError("the ray executor needs Ray: pip install 'bevbuild[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = max(1, workers)
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise BevbuildError(f"cannot start or reach Ray: {exc}", address or "ray") from None
        started = True
    try:
        task = ray.remote(num_cpus=1)(fn)
        refs = {task.remote(unit): i for i, unit in enumerate(units)}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                yield refs.pop(ref), ray.get(ref)
    finally:
        if started:
            ray.shutdown()
