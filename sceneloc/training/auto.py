"""``--minutes auto``: train in cycles until held-out training views say that more training no longer helps.

A handful of training views (evenly spaced, :func:`validation_views`) are held out of training and keyframes.
Each cycle ends with a finished model (the schedule of every phase ends within its cycle: a warm restart, as
SGDR), which localizes the held-out views as a query would, with the keyframes and with the network alone.
Training stops when every held-out view is well within the accuracy buckets, when a cycle did not improve on
the one before (a plateau), or at the cap; the model is the last cycle's, and its file says why it stopped.
Cycle budgets double the time so far (1.5, 1.5, 3 ... minutes), so a scene that needs more gets it at no more
than twice the time it needed. Where the figures behind these defaults are: docs/experiments/2026-12-18_build-to-accuracy.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sceneloc.geometry import pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.network.model_file import SceneModel

# a view is right within 5 cm / 5 degrees (metric scenes) or 1% of the camera spread / 5 degrees (SfM units); in
# a metric scene seen from close (an object 0.65 m away) within 5% of the viewing distance where that is less, so
# that the rule holds for an object as for a room (1.5 m: 5 cm) and a street (docs/experiments/2026-12-21_rules-beyond-rooms.md)
RIGHT_T_M, RIGHT_R_DEG, RIGHT_T_SPREAD, RIGHT_T_VIEW_DISTANCE = 0.05, 5.0, 0.01, 0.05
# every held-out view within 5 cm / 5 deg and their median within this share of the thresholds: done
CONVERGED_SHARE = 0.3
# ... and the network alone right on at least this share of them. 0.5 (after 2 minutes on the default room the
# keyframes had 8/8 and the network 1/8: docs/experiments/2026-12-18_build-to-accuracy.md) stopped the default
# room after 1.5 minutes at 6/8 with the network alone at 58.7% of the test lap; all of them: the network is
# trained until it carries the pose itself (issue 32; docs/experiments/2026-12-21_stop-at-the-noise-floor.md)
CONVERGED_NETWORK_SHARE = 1.0
PLATEAU_NETWORK_SHARE = 0.5  # a plateau needs the network alone right on this share of them (stop_reason)
PLATEAU_GAIN = 0.8  # a cycle whose median translation error is not below this share of the last one's: a plateau
MIN_VIEWS_TO_HOLD_OUT = 12  # scenes with fewer training views train one cycle (nothing to spare)
# Video: neighbouring views are near-duplicates, so a single held-out frame between two training frames is far
# easier than a query from another stretch of the video. Where consecutive training views step less than this
# (median; translation as a share of the viewing distance, rotation in degrees), views are held out as two whole
# stretches, each of at least STRETCH_SHARE of the views; only ``wanted`` of them are localized.
VIDEO_STEP_SHARE, VIDEO_STEP_DEG = 0.05, 8.0
STRETCH_SHARE = 1 / 24


def validation_count(n_views: int, wanted: int) -> int:
    """How many of ``n_views`` training views to hold out: ``wanted``, at most one in 12, at least 2."""
    if n_views < MIN_VIEWS_TO_HOLD_OUT or wanted <= 0:
        return 0
    return int(min(wanted, max(2, n_views // 12)))


def validation_views(names: list[str], wanted: int) -> list[str]:
    """The training views to hold out: evenly spaced, away from both ends (the ends of a video are its odd views)."""
    k = validation_count(len(names), wanted)
    if not k:
        return []
    idx = np.linspace(0, len(names) - 1, k + 2)[1:-1].round().astype(int)
    return [names[i] for i in idx]


def is_video(cam_from_world: np.ndarray, view_distance: float) -> bool:
    """Whether consecutive views (in the given order) are steps of one moving camera: near-duplicates."""
    if len(cam_from_world) < 3:
        return False
    steps = [pose_error(a, b) for a, b in zip(cam_from_world[:-1], cam_from_world[1:])]
    dt, dr = np.median(np.array(steps), 0)
    return bool(dt <= VIDEO_STEP_SHARE * view_distance and math.degrees(dr) <= VIDEO_STEP_DEG)


def held_out_stretches(names: list[str], wanted: int) -> tuple[list[str], list[str]]:
    """Video: (the views to validate on, every view of their two stretches, all left out of training).

    Two stretches centred at a third and two thirds of the video, each of at least :data:`STRETCH_SHARE` of the
    views; the validated views are spread evenly within them, so most are several frames from any training view,
    as a query from another part of the video is."""
    k = validation_count(len(names), wanted)
    if not k:
        return [], []
    n = len(names)
    length = max(int(math.ceil(k / 2)), int(math.ceil(STRETCH_SHARE * n)))
    validate_idx, stretch_idx = [], []
    for centre, count in ((n / 3, k // 2), (2 * n / 3, k - k // 2)):
        first = int(np.clip(round(centre - length / 2), 0, n - length))
        block = list(range(first, first + length))
        stretch_idx += block
        validate_idx += [block[i] for i in np.linspace(0, length - 1, count + 2)[1:-1].round().astype(int)]
    return [names[i] for i in validate_idx], [names[i] for i in stretch_idx]


def cycle_minutes(cycle: int, first: float, cap: float, done: float) -> float:
    """Budget of cycle ``cycle`` (0-based): ``first``, then as much as all cycles so far (``done``), within ``cap``."""
    want = first if cycle == 0 else done
    return max(0.0, min(want, cap - done))


@dataclass
class Validation:
    """One cycle's check on the held-out views."""

    minutes: float  # training budget so far
    right: int  # held-out views within the thresholds, with the keyframes (the queries' default)
    right_network: int  # ... with the network alone
    views: int
    median_t: float  # metres (or SfM units)
    median_r_deg: float
    threshold_t: float
    metric: bool = True  # threshold_t in metres (else a share of the camera spread, SfM units)

    def to_meta(self) -> dict:
        return {"minutes": round(self.minutes, 2), "right": self.right, "right_network": self.right_network,
                "views": self.views, "median_t": _finite(self.median_t), "median_r_deg": _finite(self.median_r_deg),
                "threshold_t": self.threshold_t, "metric": self.metric}


def _finite(x: float) -> float | None:
    return round(float(x), 5) if math.isfinite(x) else None


def threshold_t(metric: bool, world_from_cam: np.ndarray, view_distance: float | None = None) -> float:
    """The translation threshold: 5 cm in a metric scene (5% of ``view_distance``, the median camera-to-scene
    distance, where that is less), else 1% of the training cameras' spread (RMS)."""
    if metric:
        return RIGHT_T_M if view_distance is None else min(RIGHT_T_M, RIGHT_T_VIEW_DISTANCE * view_distance)
    c = world_from_cam[:, :3, 3]
    return RIGHT_T_SPREAD * float(np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1))))


def validate(model: SceneModel, views, device: str, minutes: float, thr_t: float, metric: bool = True) -> Validation:
    """Localize the held-out ``views`` (``training.keyframes.View``) with the model as its file would hold it
    (:func:`~sceneloc.network.model_file.model_in_memory`: no file is written) and score them."""
    errors = {}
    for refine in ("auto", "none"):
        loc = Localizer.from_model(model, device=device, refine=refine)
        errs = []
        for v in views:
            r = loc.localize(v.load_rgb(), K=v.K, name=v.name)
            if not r.ok:
                errs.append((math.inf, math.inf))
                continue
            dt, dr = pose_error(r.cam_from_world, np.linalg.inv(v.world_from_cam))
            errs.append((dt, math.degrees(dr)))
        errors[refine] = np.array(errs, np.float64).reshape(-1, 2)

    def right(e):
        return int(np.sum((e[:, 0] <= thr_t) & (e[:, 1] <= RIGHT_R_DEG)))

    e = errors["auto"]
    return Validation(minutes, right(e), right(errors["none"]), len(views), float(np.median(e[:, 0])),
                      float(np.median(e[:, 1])), thr_t, metric)


def stop_reason(history: list[Validation], done: float, cap: float, noise_t: float = 0.0,
                noise_r_deg: float = 0.0) -> str:
    """Why to stop after the last cycle of ``history`` ("" to go on); ``done``: minutes trained, ``cap``: the most.

    ``noise_t``, ``noise_r_deg``: how far the training poses themselves disagree (the keyframes' medians,
    training.consistency). A held-out view's error is measured against its own training pose, so it is at most
    the true error plus that pose's: the converged bound is widened by them, and a median that fell by less than
    ``noise_t`` did not improve. On tum_fr1_rpy (keyframes 1.4 cm / 0.86 deg apart) held-out medians of 2.9, 2.2,
    1.5 and 2.5 cm over four cycles kept passing the 20% test, to the 10-minute cap, while the network alone had 8
    of 8 views right throughout (docs/experiments/2026-12-21_keyframe-consistency.md); the first cycle's 2.6 cm /
    1.65 deg could never reach 1.5 cm / 1.5 deg (docs/experiments/2026-12-21_stop-at-the-noise-floor.md)."""
    last = history[-1]
    # right = ok and within the thresholds, and a keyframe pose is ok only where the network's cells agree with it
    # (sceneloc/localization/trust.py): a barely trained network does not pass as converged behind its keyframes
    if (last.right == last.views and last.right_network >= CONVERGED_NETWORK_SHARE * last.views
            and last.median_t <= CONVERGED_SHARE * last.threshold_t + noise_t
            and last.median_r_deg <= CONVERGED_SHARE * RIGHT_R_DEG + noise_r_deg):
        return (f"converged: all {last.views} held-out views within the thresholds, median {_fmt_t(last)} / "
                f"{last.median_r_deg:.2f} deg ({last.right_network} with the network alone)")
    # a plateau only once the network alone is right on half the views too: on 2,100 views of the default room
    # the keyframes had 8/8 from the first cycle and the network 0/8 after two, and stopping there left the
    # network alone at 0% of the test lap where the 600-view room, trained on to 8/8, had 71%
    # (docs/experiments/2026-12-21_scenes-of-real-size.md)
    if len(history) >= 2 and last.right_network >= PLATEAU_NETWORK_SHARE * last.views:
        prev = history[-2]
        if (last.right <= prev.right and last.right_network <= prev.right_network
                and not (last.median_t < PLATEAU_GAIN * prev.median_t and prev.median_t - last.median_t > noise_t)):
            return (f"plateau: {last.right}/{last.views} held-out views right ({last.right_network} with the network "
                    f"alone), median {_fmt_t(last)}, after {prev.right} ({prev.right_network}) and {_fmt_t(prev)} "
                    f"with half the training")
    if done >= cap - 1e-6:
        return f"cap: {cap:g} minutes of training ({last.right}/{last.views} held-out views right)"
    return ""


def _fmt_t(v: Validation) -> str:
    if not math.isfinite(v.median_t):
        return "inf"
    if not v.metric:
        return f"{v.median_t / v.threshold_t:.2f}% of spread"
    return f"{100 * v.median_t:.1f} cm" if v.median_t >= 0.01 else f"{1000 * v.median_t:.1f} mm"

