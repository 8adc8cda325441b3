"""Where generate-world cuts long sequences, so that its workers stay busy to the end.

A sequence is one job unless cutting it shortens the run: then its later frames are parts
(`generate_part`: the traffic stepped through the frames before without casting, the part's
sweeps into a staging folder) and the first frames the job that writes the log and appends
the parts' frames (`generate_sequence(..., stop=, staged=)`), queued once its parts are done.

The plan comes from a cost model in frames (a frame of a whole sequence costs 1): a job costs
`JOB_OVERHEAD` (the world build, the top-down figure) plus its frames, a part also
`REPLAY` a frame it steps through, the writing job `APPEND` a frame it appends. The run is
simulated as the queue runs it (`simulate`: the parts first, longest first, then the
sequences and writing jobs, longest first, each writing job once its parts are done), and a
sequence is cut where that shortens the simulated run by at least `MIN_GAIN` of it; no part
is shorter than `MIN_PART_FRAMES`. The bytes do not depend on the plan, only the time.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

JOB_OVERHEAD = 60.0  # frames' worth: the world build and the figure (64 x 1024: ~1.7 s)
REPLAY = 0.1  # a frame the traffic is stepped through without casting (~2-3.5 ms of ~29)
APPEND = 0.12  # a staged frame appended to the log (read the mapped file, compress, write)
MIN_PART_FRAMES = 200
MIN_GAIN = 0.03
HEAD_SHARES = [i / 40 for i in range(4, 37)]  # the writing job's share of the frames tried


@dataclass(frozen=True)
class Plan:
    """A sequence's jobs: the writing job does frames [0, stop), the parts [first, stop)."""

    frames: int
    cuts: tuple[int, ...] = ()  # the first frame of each part, ascending

    @property
    def stop(self) -> int:
        return self.cuts[0] if self.cuts else self.frames

    @property
    def parts(self) -> list[tuple[int, int]]:
        ends = [*self.cuts[1:], self.frames] if self.cuts else []
        return list(zip(self.cuts, ends, strict=True))

    def part_costs(self) -> list[float]:
        return [JOB_OVERHEAD + REPLAY * a + (b - a) for a, b in self.parts]

    def head_cost(self) -> float:
        return JOB_OVERHEAD + self.stop + APPEND * (self.frames - self.stop)


PART_PRIORITY = 1e12  # parts are dispatched before any sequence


def simulate(plans: list[Plan], workers: int, wait: bool = True) -> float:
    """The makespan, in frames, of running `plans` on `workers` as `generate_world` queues
    them: a heap of waiting jobs by priority, the parts first (longest first), then the
    sequences and writing jobs (longest first). `wait`: a writing job is queued with the
    others and waits for a part it reaches before the part is done (a local pool: every part
    has started by then); else it is queued once its last part is done (Ray)."""
    waiting: list[tuple[float, int, int, float]] = []  # (-priority, order, job, cost)
    jobs: list[tuple[int, int]] = []  # (sequence, part index; -1: the writing job)
    for i, p in enumerate(plans):
        for k, c in enumerate(p.part_costs()):
            jobs.append((i, k))
            waiting.append((-(PART_PRIORITY + c), len(jobs), len(jobs) - 1, c))
        if wait or not p.cuts:
            jobs.append((i, -1))
            waiting.append((-p.head_cost(), len(jobs), len(jobs) - 1, p.head_cost()))
    heapq.heapify(waiting)
    part_end: dict[tuple[int, int], float] = {}
    left = [len(p.cuts) for p in plans]
    running: list[tuple[float, int]] = []  # (end, job)
    now, end = 0.0, 0.0
    while waiting or running:
        while waiting and len(running) < workers:
            _, _, j, c = heapq.heappop(waiting)
            i, k = jobs[j]
            if k >= 0:
                part_end[i, k] = now + c
                heapq.heappush(running, (now + c, j))
                continue
            p = plans[i]
            t = now + JOB_OVERHEAD + p.stop
            if wait:  # its parts have all started: their ends are known
                for k, (a, b) in enumerate(p.parts):
                    t = max(t, part_end[i, k]) + APPEND * (b - a)
            else:
                t += APPEND * (p.frames - p.stop)
            heapq.heappush(running, (t, j))
        now, j = heapq.heappop(running)
        end = max(end, now)
        i, k = jobs[j]
        if k >= 0 and not wait:
            left[i] -= 1
            if left[i] == 0:
                jobs.append((i, -1))
                c = plans[i].head_cost()
                heapq.heappush(waiting, (-c, len(jobs), len(jobs) - 1, c))
    return end


def _cut(frames: int, head_share: float, parts: int) -> Plan | None:
    """The writing job's share of the frames, the rest in `parts` equal parts."""
    stop = round(frames * head_share)
    rest = frames - stop
    if parts < 1 or min(stop, rest // parts) < MIN_PART_FRAMES:
        return None
    cuts = tuple(stop + (rest * k) // parts for k in range(parts))
    return Plan(frames, cuts)


def _even(frames: int, longest: float) -> Plan:
    """The sequence in the fewest equal jobs of at most `longest` frames (whole if it fits or
    a part would be shorter than `MIN_PART_FRAMES`)."""
    n = max(1, min(-(-frames // max(1, int(longest))), frames // MIN_PART_FRAMES))
    return Plan(frames, tuple((frames * k) // n for k in range(1, n)))


def plan_parts(frames: list[int], workers: int, wait: bool = True) -> list[Plan]:
    """A plan per sequence (whole, or cut) for `workers` workers, if it shortens the simulated
    run by `MIN_GAIN` of it at least: the best of every sequence cut into equal jobs of at
    most a length (lengths around the run's ideal share a worker), then each sequence, longest
    first, given the cut (up to workers - 1 parts) that shortens the run most, twice over."""
    whole = [Plan(f) for f in frames]
    if workers < 2 or not frames:
        return whole
    plans, best = whole, simulate(whole, workers, wait)
    share = (sum(frames) + JOB_OVERHEAD * len(frames)) / workers
    for k in range(5, 13):
        trial = [_even(f, share * k / 10) for f in frames]
        span = simulate(trial, workers, wait)
        if span < best:
            plans, best = trial, span
    for _ in range(2):
        for i in sorted(range(len(frames)), key=lambda i: -frames[i]):
            for parts in range(1, workers):
                for head in HEAD_SHARES:
                    cut = _cut(frames[i], head, parts)
                    if cut is None or cut == plans[i]:
                        continue
                    trial = [*plans[:i], cut, *plans[i + 1 :]]
                    span = simulate(trial, workers, wait)
                    if span < best:
                        plans, best = trial, span
    if best > simulate(whole, workers, wait) * (1 - MIN_GAIN):
        return whole
    return plans
