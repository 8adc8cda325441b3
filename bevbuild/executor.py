"""Run independent units of work (one sequence each) locally or on a Ray cluster.

`local` runs in this process when workers == 1, else in a spawn process pool of `workers`;
`ray` runs each unit as a Ray task of one CPU (a local Ray of `workers` CPUs, or the cluster
at `ray_address`, whose workers must have bevbuild installed and see the same paths). The
function and its arguments must be picklable: a module-level function of bevbuild (Ray
workers import it by module path). Results come back as units complete, tagged with their
index, so callers can keep each unit's result as it comes.

A unit that fails does not stop the others: every unit runs, the results of those that
succeed come back, then the first failure is raised. An interrupt (or a caller that stops
iterating) cancels the units not yet started. `session` keeps one Ray connection over
several `run_units` calls (a stage's phases); `progress_channel` is how units report
progress to this process.

`run_jobs` runs `fn(job, report)` over a list of jobs, with each job's progress reported to
a callback in this process; `TaskQueue` does the same for jobs added as others complete
(work that waits for other work), highest priority first.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Literal, get_args

from .errors import BevbuildError

Executor = Literal["local", "ray"]
EXECUTORS: tuple[str, ...] = get_args(Executor)
PROBE_TIMEOUT_S = 5.0  # how long to try a Ray address before calling it unreachable


def check_executor(executor: str, where: str = "--executor") -> None:
    if executor not in EXECUTORS:
        raise BevbuildError(f"unknown executor {executor!r} ({', '.join(EXECUTORS)})", where)


def resolve_settings(
    cfg, workers: int | None, executor: str | None, ray_address: str | None
) -> tuple[int, str, str | None]:
    """(workers, executor, ray_address): the command line's where given, else the recipe
    section's (`cfg.workers`, `cfg.executor`, `cfg.ray_address`); checked."""
    workers = int(workers or cfg.workers)
    if workers < 1:
        raise BevbuildError("workers must be at least 1", "--workers")
    executor = executor or cfg.executor
    check_executor(executor)
    return workers, executor, ray_address or cfg.ray_address


def in_process(executor: str, workers: int, units: int) -> bool:
    """Whether `run_units` runs the units in this process (local, one worker or one unit)."""
    return executor == "local" and (workers <= 1 or units <= 1)


def run_units(
    fn: Callable[..., Any],
    units: Sequence[Any],
    *,
    executor: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    names: Sequence[str] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield (index, fn(unit)) for every unit, in completion order (a `TaskQueue` given them
    all at once, in order). `names` (one per unit) go into the message when a worker dies."""
    check_executor(executor)
    names = list(names) if names is not None else [f"unit {i}" for i in range(len(units))]
    queue = TaskQueue(
        executor=executor,
        workers=1 if in_process(executor, workers, len(units)) else workers,
        ray_address=ray_address,
    )
    for i, unit in enumerate(units):
        queue.add(Task(_call, (fn, unit), i, names[i], priority=-i))
    yield from queue.run()


def _call(job: tuple[Callable[..., Any], Any], report: Report | None) -> Any:
    """A plain unit as a queue's job: `fn(unit)` (it reports no progress)."""
    fn, unit = job
    return fn(unit)


def _cause(exc) -> BaseException:
    """The exception a Ray task raised, without Ray's wrapper (whose message is a traceback)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


@contextlib.contextmanager
def session(executor: str, workers: int = 1, ray_address: str | None = None) -> Iterator[None]:
    """Start (or reach) Ray once for every `run_units` inside the block; nothing for local.
    A missing Ray or an unreachable address is a BevbuildError before any work starts."""
    check_executor(executor)
    if executor != "ray":
        yield
        return
    with _ray_session(workers, ray_address):
        yield


@contextlib.contextmanager
def _ray_session(workers: int, address: str | None):
    try:
        import ray
    except ImportError:
        raise BevbuildError("the ray executor needs Ray: pip install 'bevbuild[ray]'") from None
    if address:
        _probe(address)
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if address:
            kwargs["address"] = address
        else:  # a new local Ray, even where `ray start` runs a cluster on this machine
            kwargs.update(address="local", num_cpus=max(1, workers))
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError, ray.exceptions.RayError) as exc:
            # (a cluster with token authentication and no token here: AuthenticationError)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise BevbuildError(f"cannot start or reach Ray: {first}", address or "ray") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _probe(address: str) -> None:
    """Fail fast on an address nothing answers at (ray.init retries for minutes)."""
    target = address.removeprefix("ray://")
    if target in ("auto", "local"):
        return
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise BevbuildError(
            "expected HOST:PORT, ray://HOST:PORT or auto as the Ray address", address
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_TIMEOUT_S).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise BevbuildError(f"cannot reach a Ray cluster here: {reason}", address) from None


# ---- worker processes die with their parent ------------------------------------------------

_PR_SET_PDEATHSIG = 1  # prctl(2)


def die_with_parent(parent: int) -> None:
    """Make this process (a spawned worker, the cast-ahead child) end when `parent` does, so
    a SIGKILL of the command leaves no worker running on (and writing) under PID 1: the
    kernel's parent-death signal on Linux, else a thread watching the parent's pid."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        armed = False
    if os.getppid() != parent:  # it died before the signal was armed
        os._exit(1)
    if not armed:

        def watch() -> None:
            import time

            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# ---- progress from units -------------------------------------------------------------------


class _Direct:
    """In-process units report straight to the callback."""

    def __init__(self, callback: Callable[..., None]):
        self.callback = callback

    def put(self, item: tuple) -> None:
        self.callback(*item)


@contextlib.contextmanager
def progress_channel(
    callback: Callable[..., None] | None, *, executor: str, workers: int, units: int
) -> Iterator[Any]:
    """Something a unit can `put((key, n))` on so that `callback(key, n)` runs in this process:
    the callback itself for in-process units, a Manager queue drained by a thread for a local
    pool; None for Ray tasks (a remote worker cannot reach this process: count completed
    units instead) or without a callback."""
    if callback is None or executor != "local":
        yield None
        return
    if in_process(executor, workers, units):
        yield _Direct(callback)
        return
    from multiprocessing.managers import SyncManager

    manager = SyncManager(ctx=multiprocessing.get_context("spawn"))
    manager.start(die_with_parent, (os.getpid(),))
    queue = manager.Queue()

    def drain() -> None:
        while (item := queue.get()) is not None:
            callback(*item)

    thread = threading.Thread(target=drain, name="progress", daemon=True)
    thread.start()
    try:
        yield queue
    finally:
        queue.put(None)
        thread.join(timeout=5)
        manager.shutdown()


# ---- jobs with progress --------------------------------------------------------------------

Report = Callable[[int], None]
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class _JobUnit:
    """One job wherever it runs: its function, the job, its index (or key) and the progress
    channel (None where progress cannot be reported)."""

    fn: Callable[[Any, Report | None], Any]
    job: Any
    index: Any
    channel: Any


def _run_job(unit: _JobUnit) -> Any:
    channel, index = unit.channel, unit.index
    if channel is None:
        return unit.fn(unit.job, None)

    def report(n: int) -> None:
        channel.put((index, n))

    return unit.fn(unit.job, report)


def run_jobs(
    fn: Callable[[Any, Report | None], Any],
    jobs: Sequence[Any],
    *,
    names: Sequence[str],
    executor: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    single_thread_blas: bool = False,
) -> Iterator[tuple[int, Any]]:
    """Yield (index, fn(job, report)) for every job as it completes (a `TaskQueue` given them
    all at once, in order: in this process, a spawn process pool of `workers`, or a Ray task
    each).

    `fn` is a module-level function (picklable; Ray imports it by module path) and the jobs
    picklable (frozen dataclasses). `report(n)` passes n (frames done, as `fn` and
    `on_progress` agree) to `on_progress(index, n)` in this process, through
    `progress_channel`; `report` is None without `on_progress` or where a job cannot reach
    this process (Ray tasks: the caller counts a job's progress when it completes).
    `names` (one per job) go into the message when a worker dies. `single_thread_blas`: a
    local pool's workers use one BLAS thread each (OMP/OPENBLAS/MKL_NUM_THREADS=1 in the
    environment the spawned children start with), as `workers` processes already use the
    cores (Ray sets it for its tasks)."""
    queue = TaskQueue(
        executor=executor,
        workers=1 if in_process(executor, workers, len(jobs)) else workers,
        ray_address=ray_address,
        on_progress=on_progress,
        single_thread_blas=single_thread_blas,
    )
    for i, job in enumerate(jobs):
        queue.add(Task(fn, job, i, names[i], priority=-i))
    yield from queue.run()


# ---- a queue of jobs that grows as results come in -----------------------------------------


@dataclass(frozen=True)
class Task:
    """One job of a `TaskQueue`: `fn(job, report)` (module-level, picklable, as `run_jobs`);
    `key` (hashable, picklable) tags its result and its progress; `name` goes into the message
    when a worker dies; the highest `priority` waiting runs first."""

    fn: Callable[[Any, Report | None], Any]
    job: Any
    key: Any
    name: str
    priority: float = 0.0


class TaskQueue:
    """Jobs run as they are added, highest priority first, at most `workers` at a time: in
    this process (local, one worker), in a spawn process pool of `workers`, or as Ray tasks
    of one CPU (Ray schedules them itself, in the order they are added). `run()` yields (key,
    result) as each job completes, and the loop's body may `add` the jobs that were waiting
    for that result: one set of workers for work that depends on other work.

    As `run_jobs`: a job that fails does not stop the others (those already added or added
    later), then the first failure is raised; an interrupt, or a caller that stops
    iterating, cancels what has not started; `report(n)` reaches `on_progress(key, n)` in
    this process (None on Ray: count a job when it completes); `single_thread_blas` gives a
    local pool's workers one BLAS thread each."""

    def __init__(
        self,
        *,
        executor: str = "local",
        workers: int = 1,
        ray_address: str | None = None,
        on_progress: Callable[[Any, int], None] | None = None,
        single_thread_blas: bool = False,
    ):
        check_executor(executor)
        self.executor, self.workers, self.ray_address = executor, max(1, workers), ray_address
        self.on_progress, self.single_thread_blas = on_progress, single_thread_blas
        self._waiting: list[tuple[float, int, Task]] = []  # a heap: -priority, then order added
        self._added = 0

    @property
    def reports_progress(self) -> bool:
        """Whether jobs report progress as they go (not on Ray)."""
        return self.executor == "local"

    def add(self, task: Task) -> None:
        import heapq

        heapq.heappush(self._waiting, (-task.priority, self._added, task))
        self._added += 1

    def _next(self) -> Task:
        import heapq

        return heapq.heappop(self._waiting)[2]

    def run(self) -> Iterator[tuple[Any, Any]]:
        in_process = self.executor == "local" and self.workers <= 1
        pool = self.executor == "local" and not in_process
        limit = self.single_thread_blas and pool
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        if limit:  # the spawned workers start with it (they are started as jobs are added)
            os.environ.update({k: "1" for k in _THREAD_VARS})
        try:
            # (a Manager queue is started for a pool only: `units` > 1 says "not in process")
            units = 1 if in_process else 2
            with progress_channel(
                self.on_progress, executor=self.executor, workers=self.workers, units=units
            ) as channel:
                if in_process:
                    yield from self._in_process(channel)
                elif pool:
                    yield from self._pool(channel)
                else:
                    yield from self._ray()
        finally:
            if limit:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v

    def _in_process(self, channel) -> Iterator[tuple[Any, Any]]:
        failure = None
        while self._waiting:
            task = self._next()
            try:
                result = _run_job(_JobUnit(task.fn, task.job, task.key, channel))
            except Exception as exc:  # the others still run; KeyboardInterrupt stops all
                failure = failure or exc
                continue
            yield task.key, result
        if failure is not None:
            raise failure

    def _pool(self, channel) -> Iterator[tuple[Any, Any]]:
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=ctx,
            initializer=die_with_parent,  # (workers are spawned by this thread, which lives on)
            initargs=(os.getpid(),),
        )
        failure = None
        running: dict[Any, Task] = {}
        try:
            while self._waiting or running:
                while self._waiting and len(running) < self.workers:
                    task = self._next()
                    unit = _JobUnit(task.fn, task.job, task.key, channel)
                    running[pool.submit(_run_job, unit)] = task
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = running.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        raise BevbuildError(
                            f"a worker process died while running {task.name} (out of memory?)"
                        ) from None
                    except Exception as exc:
                        failure = failure or exc
                        continue
                    yield task.key, result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if failure is not None:
            raise failure

    def _ray(self) -> Iterator[tuple[Any, Any]]:
        with _ray_session(self.workers, self.ray_address) as ray:
            remote = ray.remote(num_cpus=1)(_run_job)
            refs: dict[Any, Task] = {}
            failure = None
            try:
                while self._waiting or refs:
                    while self._waiting:
                        task = self._next()
                        refs[remote.remote(_JobUnit(task.fn, task.job, task.key, None))] = task
                    done, _ = ray.wait(list(refs), num_returns=1)
                    for ref in done:
                        task = refs.pop(ref)
                        try:
                            result = ray.get(ref)
                        except ray.exceptions.RayTaskError as exc:
                            failure = failure or _cause(exc)
                            continue
                        except ray.exceptions.RayError as exc:
                            failure = failure or BevbuildError(
                                f"Ray could not run {task.name}: {type(exc).__name__}",
                                self.ray_address or "ray",
                            )
                            continue
                        yield task.key, result
            finally:
                for ref in refs:
                    ray.cancel(ref)
            if failure is not None:
                raise failure
