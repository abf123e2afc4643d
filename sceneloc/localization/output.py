"""The localize stage's output files (docs/formats/localization_output.md): JSON, the field's text lines, a table."""
from __future__ import annotations

import math

from sceneloc.errors import InputError
from sceneloc.geometry import invert_rigid, quat_wxyz_from_matrix
from sceneloc.localization.localizer import LocalizationResult
from sceneloc.localization.selection import SelectionResult
from sceneloc.scenes.tum import format_tum_line, timestamp_of

OUTPUT_FORMAT = "sceneloc-localization"
OUTPUT_VERSION = 1


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def txt_lines(results: list[LocalizationResult], scenes: list[str | None] | None = None) -> list[str]:
    """``name qw qx qy qz tx ty tz`` (cam_from_world) for every localized image; failed ones are left out.
    With ``scenes`` (scene selection) each line ends with the image's scene."""
    lines = []
    for i, r in enumerate(results):
        if r.cam_from_world is None:
            continue
        q = quat_wxyz_from_matrix(r.cam_from_world[:3, :3])
        extra = [scenes[i]] if scenes is not None else []
        lines.append(" ".join([r.image, *map(_fmt, q), *map(_fmt, r.cam_from_world[:3, 3]), *extra]))
    return lines


def query_timestamps(queries) -> list[float]:
    """Each query's timestamp for ``--format tum``: its TUM frame's, else its file stem as a number; InputError
    naming the first image without one (checked before localizing anything)."""
    out = []
    for q in queries:
        t = q.timestamp if q.timestamp is not None else timestamp_of(q.name)
        if t is None:
            raise InputError(f"{q.name}: --format tum needs a timestamp, and this image is no TUM RGB-D frame and "
                             "its file name is not a number (e.g. 1305031910.765238.png)")
        out.append(t)
    return out


def tum_lines(results: list[LocalizationResult], timestamps: list[float]) -> list[str]:
    """``timestamp tx ty tz qx qy qz qw`` (world_from_cam, quat_xyzw: the TUM RGB-D trajectory format that evo
    and the TUM tools read) for every localized image; failed ones are left out."""
    return [format_tum_line(t, invert_rigid(r.cam_from_world)) for r, t in zip(results, timestamps)
            if r.cam_from_world is not None]


def to_json(results: list[LocalizationResult], model_path: str, threshold_px: float, precision: str | None = None,
            refine: str | None = None) -> dict:
    return {"format": OUTPUT_FORMAT, "version": OUTPUT_VERSION, "model": str(model_path),
            "threshold_px_at_640": threshold_px, "precision": precision, "refine": refine, "localized": sum(r.ok for r in results), "images": len(results),
            "results": [r.to_dict() for r in results]}


def selection_json(selections: list[SelectionResult], models_dir: str, scenes: list[str], threshold_px: float,
                   top_k: int, precision: str | None = None, refine: str | None = None) -> dict:
    """The JSON form of scene selection: as :func:`to_json`, with the scenes, and per image its ``scene``."""
    return {"format": OUTPUT_FORMAT, "version": OUTPUT_VERSION, "models": str(models_dir), "scenes": scenes,
            "top_scenes": top_k, "threshold_px_at_640": threshold_px, "precision": precision, "refine": refine,
            "localized": sum(s.ok for s in selections), "images": len(selections),
            "results": [s.to_dict() for s in selections]}


def table(results: list[LocalizationResult], scenes: list[str | None] | None = None) -> str:
    """A short human-readable table (cm, degrees are not needed here: centre in metres). ``camera``: where the
    intrinsics came from, with the lens the image was undistorted with; ``keyframes``: the keyframe pose's inliers
    and how its keyframes were chosen, or - where the pose is the network's."""
    head = ("scene",) if scenes is not None else ()
    rows = [(*head, "image", "status", "camera", "inliers", "ratio", "err px", "keyframes", "centre x y z (m)", "ms",
             "reason")]
    for i, r in enumerate(results):
        c = r.camera_center
        camera = r.intrinsics_source + (f" ({r.lens['model']})" if r.lens else "") if r.intrinsics_source else "-"
        scene = ((scenes[i] or "no scene"),) if scenes is not None else ()
        rows.append((*scene, r.image, r.status, camera, str(r.inliers) if r.points else "-", f"{r.inlier_ratio:.2f}" if r.points else "-",
                     f"{r.reprojection_error_px:.2f}" if math.isfinite(r.reprojection_error_px) else "-",
                     f"{r.keyframe_inliers} ({r.keyframe_mode})" if r.refinement else "-",
                     " ".join(f"{v:+.3f}" for v in c) if c is not None else "-", f"{r.time_ms:.0f}", r.reason))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    return "\n".join("  ".join(v.ljust(wd) for v, wd in zip(row[:-1], widths)) + "  " + row[-1] for row in rows)
