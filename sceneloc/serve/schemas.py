"""The HTTP API's request parameters and answers as pydantic models, so that FastAPI's OpenAPI page (``/docs``)
describes what the service really takes and gives (docs/formats/http_api.md)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sceneloc.geometry import intrinsics_matrix
from sceneloc.localization.queries import Query
from sceneloc.serve.sessions import SESSION_ID

_positive = {"gt": 0, "allow_inf_nan": False}


class LocalizeParams(BaseModel):
    """A query's options: in the URL's query string, or as fields of a multipart form beside the image."""

    model_config = ConfigDict(extra="forbid")

    fx: float | None = Field(None, description="focal length in pixels of the sent image (with fy, cx, cy)",
                             **_positive)
    fy: float | None = Field(None, description="focal length in pixels (with fx, cx, cy)", **_positive)
    cx: float | None = Field(None, description="principal point x in pixels, COLMAP convention (with fx, fy, cy)",
                             allow_inf_nan=False)
    cy: float | None = Field(None, description="principal point y in pixels (with fx, fy, cx)", allow_inf_nan=False)
    focal: float | None = Field(None, description="focal length in pixels, principal point at the image centre",
                                **_positive)
    fov: float | None = Field(None, description="horizontal field of view in degrees, principal point at the centre",
                              gt=0, lt=180, allow_inf_nan=False)
    scene_width: int | None = Field(None, description="with scene_height: fx, fy, cx, cy are the calibration of the "
                                    "image's scene at this size (a 7-Scenes scene's camera), used as `sceneloc "
                                    "localize` uses it: scaled to the image, after the map's camera, before EXIF",
                                    gt=0, le=100_000)
    scene_height: int | None = Field(None, description="with scene_width", gt=0, le=100_000)
    session: str | None = Field(None, description="a client's id for consecutive frames of one camera: the service "
                                "then tracks it with a motion prior", pattern=SESSION_ID.pattern, max_length=128)
    name: str | None = Field(None, description="the image's name in the answer (default: the upload's file name, "
                             "else 'upload')", max_length=256)

    @model_validator(mode="after")
    def _one_camera(self) -> LocalizeParams:
        full = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if any(full) and not all(full):
            raise ValueError("give all of fx, fy, cx, cy, or none of them")
        if sum((all(full), self.focal is not None, self.fov is not None)) > 1:
            raise ValueError("give one of fx/fy/cx/cy, focal or fov")
        scene = [v is not None for v in (self.scene_width, self.scene_height)]
        if any(scene) and not (all(scene) and all(full)):
            raise ValueError("scene_width and scene_height go together, with fx, fy, cx, cy")
        return self

    def scene_query(self, name: str) -> Query | None:
        """The query that carries the scene's calibration (fx..cy at scene_width x scene_height), or None."""
        if self.scene_width is None:
            return None
        return Query(name, Path(name), intrinsics_matrix(self.fx, self.fy, self.cx, self.cy),
                     (self.scene_width, self.scene_height))

    def K_for(self, width: int, height: int) -> np.ndarray | None:
        """The intrinsics the parameters give for an image of this size, or None (the model's defaults apply, a
        scene's calibration among them: :meth:`scene_query`)."""
        if self.scene_width is not None:
            return None
        if self.fx is not None:
            return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)
        if self.focal is not None:
            return intrinsics_matrix(self.focal, self.focal, width / 2, height / 2)
        if self.fov is not None:
            f = width / 2 / math.tan(math.radians(self.fov) / 2)
            return intrinsics_matrix(f, f, width / 2, height / 2)
        return None


class CamFromWorld(BaseModel):
    quat_wxyz: list[float] = Field(description="unit quaternion, w >= 0, of the world-to-camera rotation")
    t: list[float] = Field(description="translation in metres: X_cam = R X_world + t")


class Intrinsics(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float
    source: str = Field(description="given (by the request), map, scene (scene_width/scene_height), exif or model")


class ResultRecord(BaseModel):
    """One image's result: the record of docs/formats/localization_output.md."""

    model_config = ConfigDict(extra="forbid")

    image: str
    status: str = Field(description="ok or failed")
    reason: str = Field(description="why there is no pose; empty when ok")
    cam_from_world: CamFromWorld | None
    world_from_cam: list[list[float]] | None = Field(description="4x4 row-major camera-to-world matrix")
    camera_center: list[float] | None = Field(description="camera position in the world, metres")
    inliers: int
    points: int
    inlier_ratio: float
    reprojection_error_px: float | None
    threshold_px: float | None
    width: int
    height: int
    intrinsics: Intrinsics | None
    lens: dict | None
    time_ms: float
    time_ms_network: float
    time_ms_ransac: float
    refinement: str | None
    keyframe_mode: str | None
    keyframe_inliers: int
    time_ms_keyframes: float
    prior_used: bool = Field(description="the pose came from the session's motion prior")
    network_agreement: int = Field(description="the network's cells within the inlier threshold under the final "
                                               "pose: independent evidence for a keyframe pose")
    fallback: bool = Field(description="the session's prior disagreed with the image: full relocalization ran")


class LocalizeResponse(BaseModel):
    """``sceneloc localize --format json`` for one image, plus the scene and the session."""

    format: str = "sceneloc-localization"
    version: int
    model: str = Field(description="the scene's model file name")
    threshold_px_at_640: float
    precision: str | None
    refine: str | None
    localized: int
    images: int
    results: list[ResultRecord]
    scene: str
    session: str | None
    session_new: bool = Field(description="the session was opened by this query (first frame, or it had expired)")


class SceneMetadata(BaseModel):
    sceneloc_version: str | None
    supervision: str | None
    arch: dict | None
    training_seconds: float | None
    training_iterations: int | None
    training_frames: int | None
    int8: bool
    map_cameras: int


class SceneInfo(BaseModel):
    name: str
    model: str = Field(description="model file name")
    width: int = Field(description="training image width")
    height: int
    map_bytes: int = Field(description="size of the model file: network and keyframes")
    precision: str
    refine: str
    keyframes: int
    metadata: SceneMetadata


class ScenesResponse(BaseModel):
    scenes: list[SceneInfo]


class HealthResponse(BaseModel):
    status: str = "ok"
    scenes: int
    workers: int
    threads_per_worker: int
    queue_waiting: int
    queue_limit: int
    sessions: int


class ErrorResponse(BaseModel):
    """Every error answer: a code to branch on and one line for people."""

    error: str = Field(description="e.g. not_an_image, truncated, too_many_pixels, unknown_scene, bad_intrinsics, "
                       "unsupported_media_type, queue_full, unauthorized, timeout, internal")
    message: str
    request_id: str | None = Field(None, description="the request's id, as in the X-Request-ID header; the service's "
                                   "log names a failed request by it")
