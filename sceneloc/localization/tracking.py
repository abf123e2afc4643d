"""Tracking: consecutive frames of one camera, each localized with a motion prior from the last poses.

Frames of a video or an AR session are close together, so the camera's last confident poses predict the next
one (constant velocity: the last frame-to-frame motion applied once more). :meth:`Localizer.localize` takes that
prediction as ``prior_cam_from_world``: with keyframes it matches the keyframes near the prediction first and
skips RANSAC and retrieval where they agree and the network's cells confirm their pose; without, the prediction
is RANSAC's one hypothesis. Where the prior disagrees
with the image it falls back to full relocalization and says so (``fallback``). A :class:`Track` is one camera's
state; ``sceneloc localize --sequence`` runs one over a folder of frames, the service one per session
(:mod:`sceneloc.serve.sessions`).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sceneloc.geometry import invert_rigid
from sceneloc.localization.localizer import LocalizationResult, Localizer
from sceneloc.localization.queries import DecodedImage, Query

# after this many frames in a row without a pose the last one is too old to predict from: relocalize from scratch
MAX_MISSES = 3
# A prior that keeps disagreeing (frames too far apart for it: a client that sends one frame a second while
# walking) costs its try on every frame. After two fallbacks in a row the track skips the prior for 1, then 2, 4,
# at most 8 frames before it tries again, so that such a stream pays little more than no session
MAX_SKIP = 8


@dataclass
class Track:
    """One camera's recent poses and the prior they give for its next frame.

    ``history`` holds the last (at most two) cam_from_world of consecutive localized frames; a failed frame
    drops the velocity (the gap is unknown) and after ``max_misses`` failures in a row the track is lost.
    A pose that came from full relocalization after a disagreeing prior (``fallback``) starts the track anew:
    the camera jumped, so the old velocity says nothing. Repeated fallbacks make the track skip the prior for a
    few frames (``MAX_SKIP``).
    """

    max_misses: int = MAX_MISSES
    history: list[np.ndarray] = field(default_factory=list)
    misses: int = 0
    frames: int = 0
    fallbacks: int = 0  # in a row
    skip: int = 0  # frames left to localize without the prior (after repeated fallbacks)

    def predict(self) -> np.ndarray | None:
        """cam_from_world expected for the next frame, or None when there is nothing to predict from."""
        if not self.history:
            return None
        last = self.history[-1]
        if len(self.history) < 2:
            return last.copy()
        # constant velocity: motion = last * prev^-1 (world frame of the previous camera to the last's), once more
        motion = last @ invert_rigid(self.history[-2])
        return motion @ last

    def update(self, result: LocalizationResult) -> None:
        """Take a frame's outcome into the track."""
        self.frames += 1
        if result.fallback:
            self.fallbacks += 1
            if self.fallbacks >= 2:
                self.skip = min(2 ** (self.fallbacks - 2), MAX_SKIP)
        elif result.prior_used:
            self.fallbacks = 0
        if not result.ok or result.cam_from_world is None:
            self.misses += 1
            self.history = [] if self.misses >= self.max_misses else self.history[-1:]
            return
        self.misses = 0
        self.history = [result.cam_from_world] if result.fallback else [*self.history[-1:], result.cam_from_world]

    def reset(self) -> None:
        self.history, self.misses, self.fallbacks, self.skip = [], 0, 0, 0

    def localize(self, localizer: Localizer, image: str | Path | np.ndarray | DecodedImage,
                 K: np.ndarray | None = None, name: str | None = None, query: Query | None = None,
                 use_prior: bool = True) -> LocalizationResult:
        """Localize the camera's next frame with the track's prior (none with ``use_prior=False``: the same
        bookkeeping, for comparisons), then update the track. Bad input leaves the track as it was."""
        prior = self.predict() if use_prior and not self.skip else None
        if use_prior and self.skip:
            self.skip -= 1
        res = localizer.localize(image, K=K, name=name, query=query, prior_cam_from_world=prior)
        if not res.bad_input:
            self.update(res)
        return res


def localize_sequence(localizer: Localizer, queries: Iterable[Query], use_prior: bool = True,
                      max_misses: int = MAX_MISSES) -> Iterator[LocalizationResult]:
    """Localize consecutive frames of one camera in the order given, each with the prior of the ones before."""
    track = Track(max_misses=max_misses)
    for q in queries:
        yield track.localize(localizer, q.path, name=q.name, query=q, use_prior=use_prior)
