"""Running one phase's jobs (one sequence each) with `bevbuild.executor.run_jobs`, its
progress counted in frames."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class TaskPool:
    """Where the jobs run: `workers`, `executor` ("local" | "ray"), `ray_address` (as
    `bevbuild.executor.resolve_settings` gives them)."""

    workers: int
    executor: str
    ray_address: str | None

    def run(
        self,
        fn: Callable[..., dict],
        jobs: list,
        frames: dict[str, int],
        on_progress: Callable[[int, int], None] | None,
    ) -> Iterator[tuple[int, dict]]:
        """Yield (index, fn(job, report)) as jobs complete; `on_progress(index, n)` as frames
        are done, or (Ray tasks cannot report) a job's `frames[name]` when it completes."""
        from ..executor import run_jobs

        for i, result in run_jobs(
            fn,
            jobs,
            names=[f"sequence {job.name!r}" for job in jobs],
            executor=self.executor,
            workers=self.workers,
            ray_address=self.ray_address,
            on_progress=on_progress,
            single_thread_blas=True,
        ):
            if self.executor != "local" and on_progress is not None:
                on_progress(i, frames.get(jobs[i].name, 0))
            yield i, result
