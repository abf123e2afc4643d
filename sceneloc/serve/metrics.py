"""``GET /metrics``: counters, gauges and latency histograms in Prometheus' text format (version 0.0.4).

A small formatter rather than the prometheus_client package: a handful of series, written in one place, and no
global registry that several apps in one process (the tests) would share.
"""
from __future__ import annotations

import os
import threading
from collections import defaultdict
from collections.abc import Callable

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
# seconds: a query on 2 cores takes tens of milliseconds; a queue makes it seconds
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def failure_kind(reason: str) -> str:
    """A failed localization's reason as one of a few labels (the reasons themselves hold numbers)."""
    r = reason.lower()
    for needle, kind in (("implausible", "implausible_pose"), ("degenerate", "degenerate_inliers"),
                         ("inliers", "too_few_inliers"), ("agree", "too_few_inliers"),
                         ("ransac", "no_pose"), ("correspondences", "no_pose"), ("corners", "no_pose")):
        if needle in r:
            return kind
    return "other"


def _labels(names: tuple[str, ...], values: tuple[str, ...]) -> str:
    if not names:
        return ""
    esc = (str(v).replace("\\", "\\\\").replace("\"", "\\\"").replace("\n", "\\n") for v in values)
    return "{" + ",".join(f'{n}="{v}"' for n, v in zip(names, esc)) + "}"


def _num(x: float) -> str:
    return "+Inf" if x == float("inf") else repr(float(x)) if isinstance(x, float) else str(x)


class Metrics:
    """The service's series. ``inc``/``observe`` may be called from any thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counters: dict[str, tuple[str, tuple[str, ...], dict]] = {}
        self._hists: dict[str, tuple[str, tuple[str, ...], dict]] = {}
        self._gauges: dict[str, tuple[str, Callable[[], float], str]] = {}
        self.counter("sceneloc_queries_total", "Localization queries answered (HTTP 200), by scene and status.",
                     ("scene", "status"))
        self.counter("sceneloc_failures_total", "Queries answered without a pose, by scene and reason.",
                     ("scene", "reason"))
        self.counter("sceneloc_session_queries_total", "Queries in a session, by scene and how the motion prior "
                     "went: used, fallback (it disagreed: full relocalization), none (no prior yet).",
                     ("scene", "prior"))
        self.counter("sceneloc_rejected_total", "Requests refused with an error answer, by HTTP status and error code.",
                     ("status", "error"))
        self.histogram("sceneloc_query_seconds", "Time from a query's arrival to its answer (queue included), "
                       "by scene.", ("scene",))
        self.histogram("sceneloc_localize_seconds", "Time a worker spent on a query (decoding, network, "
                       "RANSAC, keyframes), by scene.", ("scene",))

    def counter(self, name: str, help: str, labels: tuple[str, ...]) -> None:
        self._counters[name] = (help, labels, defaultdict(int))

    def histogram(self, name: str, help: str, labels: tuple[str, ...]) -> None:
        self._hists[name] = (help, labels, {})

    def gauge(self, name: str, help: str, read: Callable[[], float], kind: str = "gauge") -> None:
        """A value read when rendered; ``kind`` "counter" for one that only grows (kept elsewhere)."""
        self._gauges[name] = (help, read, kind)

    def inc(self, name: str, *labels: str, by: int = 1) -> None:
        with self._lock:
            self._counters[name][2][labels] += by

    def observe(self, name: str, value: float, *labels: str) -> None:
        with self._lock:
            series = self._hists[name][2]
            counts, total = series.get(labels, ([0] * (len(LATENCY_BUCKETS) + 1), 0.0))
            i = next((i for i, b in enumerate(LATENCY_BUCKETS) if value <= b), len(LATENCY_BUCKETS))
            counts[i] += 1
            series[labels] = (counts, total + value)

    def value(self, name: str, *labels: str) -> int:
        """A counter's value (0 where never incremented)."""
        with self._lock:
            return self._counters[name][2].get(labels, 0)

    def render(self) -> str:
        out = []
        with self._lock:
            for name, (help, names, series) in self._counters.items():
                out += [f"# HELP {name} {help}", f"# TYPE {name} counter"]
                out += [f"{name}{_labels(names, k)} {v}" for k, v in sorted(series.items())]
            for name, (help, names, series) in self._hists.items():
                out += [f"# HELP {name} {help}", f"# TYPE {name} histogram"]
                for k, (counts, total) in sorted(series.items()):
                    cum = 0
                    for b, c in zip((*LATENCY_BUCKETS, float("inf")), counts):
                        cum += c
                        out.append(f"{name}_bucket{_labels((*names, 'le'), (*k, _num(b)))} {cum}")
                    out += [f"{name}_sum{_labels(names, k)} {_num(total)}", f"{name}_count{_labels(names, k)} {cum}"]
        for name, (help, read, kind) in self._gauges.items():
            out += [f"# HELP {name} {help}", f"# TYPE {name} {kind}", f"{name} {_num(read())}"]
        return "\n".join(out) + "\n"


def resident_bytes() -> int:
    """This process's resident memory (Linux /proc; 0 elsewhere)."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0
