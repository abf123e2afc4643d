"""Lens models of query photos: a photo from the mapped camera is undistorted exactly as ``sceneloc map``
undistorted the training images, and a photo with OpenCV distortion coefficients from the command line by
OpenCV.

The map's camera (docs/formats/model_file.md, ``meta["cameras"]``) is a COLMAP camera model. Mapping undistorts
with ``pycolmap.undistort_images`` (default ``UndistortCameraOptions``), which picks a pinhole camera of its own
size and principal point; the same ``pycolmap.undistort_camera`` gives that camera here, and each of its pixels
is looked up through pycolmap's two camera models and resampled bilinearly by OpenCV (``cv2.remap``, one table
per camera, built once): pycolmap's own ``undistort_image`` does the same arithmetic, but an order of magnitude
slower per photo than the table.
"""
from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap

from sceneloc.geometry import undistorted_pinhole, undistortion_maps
from sceneloc.mapping.sfm import UNDISTORTED_MODELS

LENS_MODES = ("auto", "map", "none")  # Localizer(lens=...), ``sceneloc localize --camera``


@dataclass
class MapCamera:
    """One camera of the map a model was trained on: its lens (COLMAP model and parameters at ``width`` x
    ``height``) and how many of the training images it took."""

    model: str
    width: int
    height: int
    params: list[float]
    images: int = 0
    _tables: tuple | None = field(default=None, repr=False)
    _cameras: tuple | None = field(default=None, repr=False)
    # the cameras and the tables are built once under it: a service's workers undistort at once
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @classmethod
    def from_meta(cls, d: dict) -> MapCamera:
        return cls(str(d["model"]), int(d["width"]), int(d["height"]), [float(v) for v in d["params"]],
                   int(d.get("images", 0)))

    @property
    def distorted(self) -> bool:
        return self.model not in UNDISTORTED_MODELS

    @property
    def cameras(self) -> tuple[pycolmap.Camera, pycolmap.Camera]:
        """(this lens as a pycolmap camera, the pinhole camera of its undistorted images), built once."""
        if self._cameras is None:
            with self._lock:
                if self._cameras is None:
                    cam = pycolmap.Camera(model=self.model, width=self.width, height=self.height, params=self.params)
                    pin = cam if not self.distorted else undistorted_pinhole(self.model, self.width, self.height,
                                                                             self.params)
                    self._cameras = (cam, pin)
        return self._cameras

    @property
    def K(self) -> np.ndarray:
        """Intrinsics of the undistorted image (COLMAP pixel convention, as everywhere in sceneloc)."""
        return self.cameras[1].calibration_matrix()

    @property
    def undistorted_size(self) -> tuple[int, int]:
        pin = self.cameras[1]
        return int(pin.width), int(pin.height)

    def undistort(self, rgb: np.ndarray) -> np.ndarray:
        """The photo as the training images were undistorted (size :attr:`undistorted_size`)."""
        if not self.distorted:
            return rgb
        if self._tables is None:
            with self._lock:
                if self._tables is None:
                    _, map_x, map_y = undistortion_maps(self.model, self.width, self.height, self.params)
                    self._tables = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        return cv2.remap(rgb, *self._tables, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def map_cameras(meta: dict) -> list[MapCamera]:
    """The cameras a model file records (none for models trained on 7-Scenes scenes or by older sceneloc)."""
    return [MapCamera.from_meta(d) for d in meta.get("cameras") or []]


def camera_for_size(cameras: Sequence[MapCamera], width: int, height: int) -> MapCamera | None:
    """The map camera a photo of this size comes from (the one that took most training images), or None."""
    same = [c for c in cameras if (c.width, c.height) == (width, height)]
    return max(same, key=lambda c: c.images) if same else None


def undistort_opencv(rgb: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """A photo undistorted with OpenCV's model (k1, k2, p1, p2[, k3]); the result keeps ``K`` and the size.

    ``K`` is in COLMAP's pixel convention; OpenCV's has the first pixel's centre at 0."""
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    return cv2.undistort(rgb, K_cv, np.asarray(dist, np.float64))


def lens_record(model: str, params, width: int, height: int, undistorted: tuple[int, int]) -> dict:
    """The ``lens`` field of a localization result: which lens the photo was undistorted with."""
    return {"model": model, "params": [float(v) for v in params], "width": width, "height": height,
            "undistorted_width": undistorted[0], "undistorted_height": undistorted[1]}

