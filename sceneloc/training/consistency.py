"""Whether a scene's keyframes may replace the network's poses, or only check them: measured at training.

A keyframe pose is pinned to the pose and depth of the one or three training views it matched, the network's
pose to what every training view taught it. Where the training poses agree with each other to a millimetre (a
rendered room, a calibrated object) the keyframes are the more precise; where they do not (tum_fr1_rpy's motion
capture on a camera turning at 50 deg/s: one keyframe is 5-6 cm / 4 deg off the others) a query inherits the
error of whichever keyframe it matched most, and the network, averaging, is closer. So training measures both
against the keyframes' stored poses: each keyframe's pose from its neighbours' points
(:func:`~sceneloc.localization.keyframes.leave_one_out_errors`) and the network's pose of the same views. Where
the keyframes' 90th percentile is more than :data:`KEYFRAMES_WORSE` times the network's, queries keep the
network's pose and the keyframes only check it and stand in where the network finds none (``refine`` "check").
The figures: docs/experiments/2026-12-21_keyframe-consistency.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sceneloc.geometry import pose_error
from sceneloc.localization.keyframes import leave_one_out_errors
from sceneloc.localization.localizer import Localizer
from sceneloc.network.keyframes import Keyframes
from sceneloc.network.model_file import SceneModel

SAMPLE = 100  # keyframes (and views) measured: evenly spaced, so that 1,000 keyframes cost what 100 do
# 90th percentiles, keyframes against the network: tum_fr1_rpy 4.4 cm against 1.9-2.5 cm (check); the default
# room 0.9 mm against 3.9 cm, dino_ring 0.7 against 21 mm, Strecha 0.2-1.3 cm against 7.6-22 cm (refine). Only
# TUM comes near the margin (1.8-2.3x); it keeps refinement where the two are close
# (docs/experiments/2026-12-21_keyframe-consistency.md)
KEYFRAMES_WORSE = 1.5
MIN_MEASURED = 8  # fewer keyframes with a pose from their neighbours: no evidence against them, they refine


@dataclass
class Consistency:
    """The keyframes' and the network's disagreement with the keyframes' stored poses (distance units of the
    scene, degrees), and what follows: ``refine`` True where keyframe poses replace the network's."""

    keyframes_median_t: float
    keyframes_p90_t: float
    keyframes_p90_r_deg: float
    keyframes_measured: int
    network_median_t: float
    network_p90_t: float
    network_p90_r_deg: float
    network_measured: int
    refine: bool
    keyframes_median_r_deg: float = 0.0  # last: the auto stop's noise floor in rotation (training.auto.stop_reason)

    def to_meta(self) -> dict:
        """Plain values for the model file: distances rounded, inf (nothing measured) as None."""
        def plain(v):
            return (round(v, 6) if math.isfinite(v) else None) if isinstance(v, float) else v
        return {k: plain(v) for k, v in self.__dict__.items()}

    def noise_floor(self) -> tuple[float, float]:
        """How far the keyframes' poses disagree with each other (median distance, degrees): what held-out views,
        scored against poses like theirs, cannot get below (training.auto.stop_reason); 0 where none was measured."""
        return tuple(x if math.isfinite(x) else 0.0 for x in (self.keyframes_median_t, self.keyframes_median_r_deg))

    def summary(self, length) -> str:
        """One line for a person; ``length`` formats a distance (trust.SceneExtent.length)."""
        if min(self.keyframes_measured, self.network_measured) < MIN_MEASURED:  # as decide() has it
            return "keyframes refine the network's poses (too few measured to compare)"
        verb = "refine the network's poses" if self.refine else "only check the network's poses"
        return (f"keyframes {verb}: their poses agree with each other to {length(self.keyframes_p90_t)} / "
                f"{self.keyframes_p90_r_deg:.1f} deg (90th percentile), the network with them to "
                f"{length(self.network_p90_t)} / {self.network_p90_r_deg:.1f} deg")


def _stats(err_n2: np.ndarray) -> tuple[float, float, float, int, float]:
    """(median distance, 90th percentile distance, 90th percentile degrees, measured, median degrees)."""
    fin = np.isfinite(err_n2[:, 0])
    if not fin.any():
        return math.inf, math.inf, math.inf, 0, math.inf
    e = err_n2[fin]
    return (float(np.median(e[:, 0])), float(np.percentile(e[:, 0], 90)),
            math.degrees(float(np.percentile(e[:, 1], 90))), int(fin.sum()), math.degrees(float(np.median(e[:, 1]))))


def network_errors(model: SceneModel, keyframes: Keyframes, views: dict[str, tuple[np.ndarray, np.ndarray]],
                   device: str, sample: int = SAMPLE) -> np.ndarray:
    """(n, 2) errors of the network's own pose (``refine`` none, no verdict) of the keyframe views in ``views``
    (name: (RGB or gray uint8 image, its K)) against their stored poses; inf where it found none."""
    loc = Localizer.from_model(model, device=device, refine="none", trust=False)
    names = [n for n in keyframes.names if n in views]
    idx = np.linspace(0, len(names) - 1, min(sample, len(names))).round().astype(int) if names else []
    row = {n: i for i, n in enumerate(keyframes.names)}
    out = np.full((len(idx), 2), np.inf)
    for k, j in enumerate(idx):
        img, K = views[names[j]]
        rgb = np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img
        r = loc.localize(rgb, K=K, name=names[j])
        if r.ok:
            out[k] = pose_error(r.cam_from_world, np.linalg.inv(keyframes.world_from_cam[row[names[j]]]))
    return out


def keyframe_errors(keyframes: Keyframes, K: np.ndarray, width: int) -> np.ndarray:
    """:func:`~sceneloc.localization.keyframes.leave_one_out_errors` of up to :data:`SAMPLE` keyframes, through
    a camera ``K`` of an image ``width`` wide (any camera does: their corners are their points projected back)."""
    return leave_one_out_errors(keyframes, K, width, SAMPLE)


def measure(model: SceneModel, keyframes: Keyframes, views: dict[str, tuple[np.ndarray, np.ndarray]], device: str,
            keyframe_err: np.ndarray) -> Consistency:
    """Both disagreements and the decision. ``views``: as :func:`network_errors` takes them; ``keyframe_err``:
    :func:`keyframe_errors` (they depend on the keyframes' poses and points only, so once per set of keyframes)."""
    return decide(keyframe_err, network_errors(model, keyframes, views, device))


def decide(keyframe_err: np.ndarray, network_err: np.ndarray) -> Consistency:
    """The decision from both sets of (distance, radians) errors: the keyframes refine unless their 90th
    percentile distance is more than :data:`KEYFRAMES_WORSE` times the network's, with at least
    :data:`MIN_MEASURED` measured on each side."""
    kf, net = _stats(keyframe_err), _stats(network_err)
    refine = True
    if kf[3] >= MIN_MEASURED and net[3] >= MIN_MEASURED:
        refine = not kf[1] > KEYFRAMES_WORSE * net[1]
    return Consistency(*kf[:4], *net[:4], refine, keyframes_median_r_deg=kf[4])
