"""The service's sessions: a :class:`~sceneloc.localization.tracking.Track` per (scene, session id), bounded in
number (the least recently used dropped first) and expiring after a timeout, so memory stays flat whatever
clients send."""
from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict

from sceneloc.localization.tracking import Track

SESSION_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")


class SessionStore:
    """Thread-safe: the event loop opens sessions, worker threads use their tracks (one query of a session at a
    time: :class:`sceneloc.serve.dispatch.Dispatcher` serialises them)."""

    def __init__(self, max_sessions: int, timeout_s: float, clock=time.monotonic):
        self.max_sessions, self.timeout_s, self._clock = max_sessions, timeout_s, clock
        self._tracks: OrderedDict[tuple[str, str], tuple[Track, float]] = OrderedDict()
        self._lock = threading.Lock()
        self.dropped = 0  # for the least recently used when full
        self.expired = 0

    def get(self, scene: str, session: str) -> tuple[Track, bool]:
        """(the session's track, whether it is new): opened where absent or expired, marked as used now."""
        now = self._clock()
        key = (scene, session)
        with self._lock:
            self._expire(now)
            entry = self._tracks.pop(key, None)
            new = entry is None
            track = Track() if new else entry[0]
            self._tracks[key] = (track, now)  # at the end: most recently used
            while len(self._tracks) > self.max_sessions:
                self._tracks.popitem(last=False)
                self.dropped += 1
            return track, new

    def close(self, scene: str, session: str) -> bool:
        with self._lock:
            return self._tracks.pop((scene, session), None) is not None

    def __len__(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._tracks)

    def _expire(self, now: float) -> None:
        # least recently used first, so expired ones sit at the front
        while self._tracks:
            key, (_, used) = next(iter(self._tracks.items()))
            if now - used <= self.timeout_s:
                break
            del self._tracks[key]
            self.expired += 1
