"""The memory this machine can give, and the one rule for work estimated before it starts: a
stage (accumulate, generate-world) or a store read (`bevbuild.store_reads`) whose estimate
exceeds it is refused with the numbers, before anything is allocated."""

from __future__ import annotations

import os

UNKNOWN_BUDGET = 8 * 2**30  # the budget of reads where the machine's memory cannot be read


def available_bytes() -> int | None:
    """Memory this machine can still give (MemAvailable), else its physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def read_budget() -> int:
    """Bytes one read of a store may decode at once: half the available memory, so a store
    whose metadata asks for more is refused instead of growing until the kernel kills it."""
    have = available_bytes()
    return UNKNOWN_BUDGET if have is None else have // 2


def gigabytes(n: int | float) -> str:
    return f"{n / 1e9:.1f} GB"
