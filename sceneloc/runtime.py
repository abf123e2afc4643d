"""The machine as this process sees it: its cores, and running work beside it on the others."""
from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


def cpu_threads() -> int:
    """CPU cores this process may run on (its affinity, not the machine's count), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def split_cores() -> tuple[set[int], set[int]] | None:
    """(main cores, side core): the last usable core for side work and the rest; None with one core."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return (set(cores[:-1]), {cores[-1]}) if len(cores) >= 2 else None


@contextmanager
def pinned(cores: set[int] | None) -> Iterator[None]:
    """Run the block on ``cores`` only (None: unchanged), then restore the affinity."""
    if not cores:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cores)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)
