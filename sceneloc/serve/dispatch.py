"""Queries off the event loop: a fixed set of worker threads, a bounded FIFO of waiting queries.

Threads, not processes: torch, OpenCV and pycolmap release the GIL in their kernels, and one process keeps every
model once in memory. Queries start in arrival order, except that a session's frames run one at a time and in
order (each needs the pose of the one before: :mod:`sceneloc.localization.tracking`). A full queue refuses at
once (:class:`QueueFull`, which the service answers with 503 and Retry-After) instead of growing memory.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any


class QueueFull(Exception):
    """The queue holds ``max_queue`` waiting queries; ``retry_after_s`` estimates when a place frees up."""

    def __init__(self, retry_after_s: int):
        super().__init__(f"the queue is full; retry in {retry_after_s} s")
        self.retry_after_s = retry_after_s


@dataclass
class _Job:
    fn: Callable[[], Any]
    key: Hashable | None  # jobs with the same key run one at a time, in order
    future: Future = field(default_factory=Future)


class Dispatcher:
    """``workers`` threads running submitted callables; at most ``max_queue`` waiting."""

    def __init__(self, workers: int, max_queue: int, name: str = "sceneloc-worker"):
        self.workers, self.max_queue = workers, max_queue
        self._jobs: deque[_Job] = deque()
        self._busy_keys: set = set()
        self._cv = threading.Condition()
        self._running = 0
        self._closed = False
        self._mean_s = 0.05  # running mean of a job's time, for Retry-After
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True) for i in range(workers)]
        for t in self._threads:
            t.start()

    @property
    def waiting(self) -> int:
        return len(self._jobs)

    @property
    def running(self) -> int:
        return self._running

    def submit(self, fn: Callable[[], Any], key: Hashable | None = None) -> Future:
        """Queue ``fn``; its Future gets the result (or exception). QueueFull when ``max_queue`` jobs wait."""
        with self._cv:
            if self._closed:
                raise RuntimeError("dispatcher is closed")
            if len(self._jobs) >= self.max_queue:
                raise QueueFull(self._retry_after())
            job = _Job(fn, key)
            self._jobs.append(job)
            self._cv.notify()
            return job.future

    def _retry_after(self) -> int:
        # the queue drains at about workers / mean job time per second; say when half of it will have gone
        return max(1, min(60, math.ceil(0.5 * len(self._jobs) * self._mean_s / max(1, self.workers))))

    def _next(self) -> _Job | None:
        """The first waiting job whose key is not running (caller holds the lock)."""
        for i, job in enumerate(self._jobs):
            if job.key is None or job.key not in self._busy_keys:
                del self._jobs[i]
                return job
        return None

    def _work(self) -> None:
        while True:
            with self._cv:
                job = self._next()
                while job is None:
                    if self._closed:
                        return
                    self._cv.wait()
                    job = self._next()
                if job.key is not None:
                    self._busy_keys.add(job.key)
                self._running += 1
            t0 = time.perf_counter()
            try:
                if job.future.set_running_or_notify_cancel():  # False: the client went away while it waited
                    try:
                        job.future.set_result(job.fn())
                    except BaseException as e:  # noqa: BLE001 - handed to the waiting request
                        job.future.set_exception(e)
            finally:
                dt = time.perf_counter() - t0
                with self._cv:
                    self._mean_s = 0.9 * self._mean_s + 0.1 * dt
                    self._running -= 1
                    if job.key is not None:
                        self._busy_keys.discard(job.key)
                    self._cv.notify_all()  # a job waiting on this key may run now

    def close(self, timeout: float = 5.0) -> None:
        """Let the running jobs finish, cancel the waiting ones, stop the threads."""
        with self._cv:
            self._closed = True
            while self._jobs:
                self._jobs.popleft().future.cancel()
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout)
