"""Relocalization metrics: per-frame pose errors, accuracy buckets and their aggregation over scenes.

A frame that a method failed to localize has an infinite error: it counts in ``frames``, never within a
threshold, and pushes medians up (a median of more than half failures is infinite). Infinite values are
written to JSON as ``null`` (see docs/formats/benchmark_report.md).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sceneloc.geometry import pose_error

# (translation threshold in metres, rotation threshold in degrees, report key)
BUCKETS: tuple[tuple[float, float, str], ...] = (
    (0.02, 2.0, "acc_2cm_2deg"),
    (0.05, 5.0, "acc_5cm_5deg"),
    (0.10, 10.0, "acc_10cm_10deg"),
)
# a pose reported ok but this far off is a confident wrong pose (issue "Real scenes": the target is none)
WRONG_T_M, WRONG_R_DEG = 0.25, 10.0
METRIC_KEYS: tuple[str, ...] = ("frames", "localized", *(b[2] for b in BUCKETS), "median_t_m", "median_r_deg",
                                "query_ms_median", "query_ms_p90", "build_s", "map_bytes", "wrong_ok")


def frame_errors(cam_from_world_est: Sequence[np.ndarray | None],
                 cam_from_world_gt: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Translation (metres) and rotation (degrees) errors per frame; ``None`` (a failure) gives inf."""
    if len(cam_from_world_est) != len(cam_from_world_gt):
        raise ValueError(f"{len(cam_from_world_est)} estimates for {len(cam_from_world_gt)} ground-truth poses")
    t_m = np.full(len(cam_from_world_gt), np.inf)
    r_deg = np.full(len(cam_from_world_gt), np.inf)
    for i, (est, gt) in enumerate(zip(cam_from_world_est, cam_from_world_gt)):
        if est is None or not np.all(np.isfinite(est)):
            continue
        dt, dr = pose_error(np.asarray(est, np.float64), np.asarray(gt, np.float64))
        t_m[i], r_deg[i] = dt, math.degrees(dr)
    return t_m, r_deg


def accuracy(t_m: np.ndarray, r_deg: np.ndarray, max_t_m: float, max_r_deg: float) -> float:
    """Fraction (0..1) of frames within both thresholds; failures (inf) are never within."""
    if len(t_m) == 0:
        return 0.0
    return float(np.mean((np.asarray(t_m) <= max_t_m) & (np.asarray(r_deg) <= max_r_deg)))


def wrong_ok(t_m: np.ndarray, r_deg: np.ndarray) -> int:
    """Frames localized (finite error) but more than 25 cm or 10 degrees off: confident wrong poses."""
    t_m, r_deg = np.asarray(t_m), np.asarray(r_deg)
    return int(np.sum(np.isfinite(t_m) & ((t_m > WRONG_T_M) | (r_deg > WRONG_R_DEG))))


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if len(x) else math.inf


def summarize(t_m: np.ndarray, r_deg: np.ndarray, query_ms: Sequence[float], build_s: float | None,
              map_bytes: int | None) -> dict:
    """The report entry of one method on one scene (keys: METRIC_KEYS)."""
    t_m, r_deg = np.asarray(t_m, np.float64), np.asarray(r_deg, np.float64)
    q = np.asarray(query_ms, np.float64)
    out: dict = {"frames": int(len(t_m)), "localized": int(np.sum(np.isfinite(t_m)))}
    for max_t, max_r, key in BUCKETS:
        out[key] = accuracy(t_m, r_deg, max_t, max_r)
    out["median_t_m"] = _median(t_m)
    out["median_r_deg"] = _median(r_deg)
    out["wrong_ok"] = wrong_ok(t_m, r_deg)
    out["query_ms_median"] = _median(q)
    out["query_ms_p90"] = float(np.percentile(q, 90)) if len(q) else math.inf
    out["build_s"] = None if build_s is None else float(build_s)
    out["map_bytes"] = None if map_bytes is None else int(map_bytes)
    return out


def average(entries: Sequence[dict]) -> dict:
    """Mean of every key over scenes (the 7-Scenes protocol averages per-scene accuracies).

    A key that is unknown (None) or infinite in any scene is unknown / infinite in the average. ``wrong_ok`` is
    summed: confident wrong poses are counted, not averaged away.
    """
    out = {}
    for key in METRIC_KEYS:
        vals = [e.get(key) for e in entries]
        if not vals or any(v is None for v in vals):
            out[key] = None
        else:
            out[key] = float(np.sum(vals) if key == "wrong_ok" else np.mean(np.asarray(vals, np.float64)))
    return out


def json_safe(obj):
    """Replace non-finite floats by None (strict JSON has no Infinity/NaN), recursively."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
