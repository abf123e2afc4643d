"""Keyframes: training views kept in the model file for precise queries (docs/formats/model_file.md).

Their corners (OpenCV: ORB in video, SIFT in photo collections) with world points (lifted with depth maps, or
triangulated from the training poses: :mod:`sceneloc.training.keyframes`) and a global descriptor (GeM of the
final encoder's features). Training builds them; queries detect corners of the same kind and match them against
them (:mod:`sceneloc.localization.keyframes`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

# Keyframes are as many as cover the training poses (training.coverage: 74 on the default room, whose 75 evenly
# spaced ones of 1000 corners took 3.3 MB; twice as many were as precise for twice the bytes, fewer corners less
# precise: docs/experiments/2026-12-18_guided-matching-75-keyframes.md), at most this many (about 44 MB): a
# building of many rooms needs hundreds (docs/experiments/2026-12-21_scenes-of-real-size.md)
MAX_KEYFRAMES = 1000
ORB_FEATURES = 1000  # per keyframe and per query
ORB_FAST_THRESHOLD = 10  # OpenCV's default (20) finds too few corners on smooth walls
# one scale: keyframes are picked near the query, so scales match, and the finest corners pin poses best
# (benchmarks/bench_keyframes.py; docs/experiments/2026-12-17_keyframes.md)
ORB_LEVELS = 1
# photo collections (``sceneloc map`` folders) are another matter: their views are metres apart and see the same
# surfaces at other scales; on Lund one scale matched no held-out photo, 8 scales (ORB's default) some
# (docs/experiments/2026-12-18_guided-matching-75-keyframes.md)
ORB_LEVELS_PHOTOS = 8
# photo collections get SIFT corners instead (training.keyframes picks them): with 8 ORB scales, and with more ORB
# corners, the keyframes still confirmed too few of Lund's held-out photos; SIFT's, with the map's own points,
# more (docs/experiments/2026-12-18_sift-keyframes.md). Video keeps ORB, an order of magnitude faster to detect,
# at the one scale measured best there (ORB_LEVELS)
# per keyframe and per query: 2000 gave more keyframe points and inliers than 1000 for a little more time; 4000
# more again, for 2.7 times the keyframes' build time (docs/experiments/2026-12-18_sift-keyframes.md)
SIFT_FEATURES = 2000
CORNER_KINDS = ("orb", "sift")  # the corner kinds keyframes (and so their queries) may use
DESCRIPTOR_BYTES = {"orb": 32, "sift": 128}  # uint8 per corner
CORNERS_PER_VIEW = {"orb": ORB_FEATURES, "sift": SIFT_FEATURES}  # each kind's default
RATIO = 0.8  # Lowe's ratio test, on Hamming (ORB) or L2 (SIFT) distances
DEPTH_EDGE = 0.05  # a corner whose 5x5 neighbourhood spans more depth than this share of its own is on an edge
GEM_P = 3.0


@dataclass
class Keyframes:
    """Keyframes of one scene: poses, corner descriptors and their world points (CSR by keyframe), global
    descriptors."""

    names: list[str]
    world_from_cam: np.ndarray  # (N, 4, 4)
    offsets: np.ndarray  # (N + 1,) keyframe i's features are rows offsets[i]:offsets[i + 1]
    descriptors: np.ndarray  # (M, DESCRIPTOR_BYTES[corner_kind]) uint8: ORB's bits, or SIFT's histogram
    xyz: np.ndarray  # (M, 3) float32 world points, metres
    gem: np.ndarray  # (N, C) float32, unit length
    # where the points came from: "depth" maps, "triangulation" from the training poses, or "map+triangulation"
    # (the map folder's SfM points where a SIFT corner sits on one of its observations, triangulated elsewhere)
    lift: str = "depth"
    orb_levels: int = ORB_LEVELS  # the scales ORB looked at, in keyframes and so in queries
    corner_kind: str = "orb"  # "orb" or "sift": queries detect the same (files before it: ORB)
    corners_per_view: int = ORB_FEATURES  # the detector's corner count, in keyframes and so in queries
    cover_share: float = 0.0  # training's coverage radius (share of the view distance); not in the model file

    def __len__(self) -> int:
        return len(self.names)

    def nbytes(self) -> int:
        """What the keyframes add to a model file's tensors."""
        return int(sum(a.nbytes for a in (self.world_from_cam, self.offsets, self.descriptors, self.xyz, self.gem)))

    def features(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.offsets[i], self.offsets[i + 1]
        return self.descriptors[a:b], self.xyz[a:b]

    def nearest(self, cam_from_world: np.ndarray, k: int) -> np.ndarray:
        """The k keyframes closest to a camera by :func:`view_distance`."""
        return np.argsort(view_distance(self.world_from_cam, np.linalg.inv(cam_from_world)))[:k]

    def most_similar(self, gem_c: np.ndarray, k: int) -> np.ndarray:
        return np.argsort(-(self.gem @ gem_c))[:k]

    def to_payload(self) -> dict:
        """Tensors and plain values only (model files load with ``weights_only=True``)."""
        return {"names": list(self.names), "world_from_cam": torch.from_numpy(self.world_from_cam.astype(np.float64)),
                "offsets": torch.from_numpy(self.offsets.astype(np.int64)),
                "descriptors": torch.from_numpy(np.ascontiguousarray(self.descriptors, np.uint8)),
                "xyz": torch.from_numpy(self.xyz.astype(np.float32)), "gem": torch.from_numpy(self.gem.astype(np.float16)),
                "lift": self.lift, "orb_levels": int(self.orb_levels), "corner_kind": self.corner_kind,
                "corners_per_view": int(self.corners_per_view)}

    @classmethod
    def from_payload(cls, d: dict) -> "Keyframes":
        kf = cls(list(d["names"]), d["world_from_cam"].numpy(), d["offsets"].numpy(), d["descriptors"].numpy(),
                 d["xyz"].numpy(), d["gem"].float().numpy(), str(d.get("lift", "depth")),
                 int(d.get("orb_levels", ORB_LEVELS)), str(d.get("corner_kind", "orb")))
        if kf.corner_kind not in CORNER_KINDS:
            raise ValueError(f"keyframes of unknown corner kind {kf.corner_kind!r} (known: {', '.join(CORNER_KINDS)})")
        kf.corners_per_view = int(d.get("corners_per_view", CORNERS_PER_VIEW[kf.corner_kind]))
        n, m = len(kf.names), int(kf.offsets[-1])
        if not (kf.world_from_cam.shape == (n, 4, 4) and kf.offsets.shape == (n + 1,) and kf.gem.shape[0] == n
                and kf.descriptors.shape == (m, DESCRIPTOR_BYTES[kf.corner_kind]) and kf.xyz.shape == (m, 3)):
            raise ValueError("keyframe arrays do not fit together")
        return kf

    def detector(self):
        """A detector of the keyframes' corner kind, count and scales, for queries matched with them."""
        return detector(self.corner_kind, self.orb_levels, self.corners_per_view)

    def matcher(self) -> cv2.BFMatcher:
        return matcher(self.corner_kind)

    def matchable(self, descriptors: np.ndarray) -> np.ndarray:
        return matchable(descriptors, self.corner_kind)


def view_distance(world_from_cam_n44: np.ndarray, world_from_cam_44: np.ndarray) -> np.ndarray:
    """How far apart views are: camera distance (m) plus the angle between viewing directions / 30 degrees."""
    dist = np.linalg.norm(world_from_cam_n44[:, :3, 3] - world_from_cam_44[:3, 3], axis=1)
    cos = np.clip(world_from_cam_n44[:, :3, 2] @ world_from_cam_44[:3, 2], -1, 1)
    return dist + np.degrees(np.arccos(cos)) / 30.0


def orb(features: int = ORB_FEATURES, levels: int = ORB_LEVELS):
    return cv2.ORB_create(nfeatures=features, fastThreshold=ORB_FAST_THRESHOLD, nlevels=levels)


def sift(features: int = SIFT_FEATURES):
    """OpenCV's SIFT (``features`` corners) with Lowe's parameters and uint8 descriptors:
    OpenCV scales the normalised histogram by 512 and rounds it to integers of at most 255 either way, so uint8
    stores them exactly in a quarter of float32's bytes.

    Precise upscaling: OpenCV's default doubling of the image puts every corner a quarter pixel down and right
    of COLMAP's corners of the same image (OpenCV's documentation calls it a localization bias); with it they
    agree (docs/experiments/2026-12-18_sift-keyframes.md), which is what lets keyframes take the map's points.
    """
    # by keyword: positionally, OpenCV's first overload would take CV_8U (0) for enable_precise_upscale
    return cv2.SIFT_create(nfeatures=features, nOctaveLayers=3, contrastThreshold=0.04,
                           edgeThreshold=10.0, sigma=1.6, descriptorType=cv2.CV_8U, enable_precise_upscale=True)


def detector(corner_kind: str = "orb", levels: int = ORB_LEVELS, features: int | None = None):
    """The corner detector of one kind (``CORNER_KINDS``): ORB with ``levels`` scales, or SIFT; ``features``
    corners (default: ``ORB_FEATURES``, ``SIFT_FEATURES``)."""
    if corner_kind not in CORNER_KINDS:
        raise ValueError(f"unknown corner kind {corner_kind!r} (known: {', '.join(CORNER_KINDS)})")
    features = features or CORNERS_PER_VIEW[corner_kind]
    return sift(features) if corner_kind == "sift" else orb(features, levels)


def matcher(corner_kind: str = "orb") -> cv2.BFMatcher:
    """Exact nearest neighbours with the kind's distance: Hamming for ORB's bits, L2 for SIFT's histograms (give
    it :func:`matchable` rows)."""
    return cv2.BFMatcher(cv2.NORM_L2 if corner_kind == "sift" else cv2.NORM_HAMMING)


def matchable(descriptors: np.ndarray, corner_kind: str = "orb") -> np.ndarray:
    """Descriptors as the matcher takes them fastest: SIFT's uint8 rows as float32, since OpenCV's L2 on uint8
    took several times as long (docs/experiments/2026-12-18_sift-keyframes.md); ORB's bits as they are."""
    return descriptors.astype(np.float32) if corner_kind == "sift" else descriptors


def detect(gray_hw: np.ndarray, detector=None) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``detector`` (default: ORB) as (uv_n2 in COLMAP's pixel convention, uint8 descriptors (n, B))."""
    det = detector or orb()
    kp, des = det.detectAndCompute(gray_hw, None)
    if des is None or not kp:
        return np.zeros((0, 2)), np.zeros((0, det.descriptorSize()), np.uint8)
    return np.array([k.pt for k in kp], np.float64) + 0.5, des  # OpenCV puts the first pixel's centre at 0


def lift(uv_n2: np.ndarray, depth_hw: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) of pixels from a depth map, and which are usable (valid depth, not on an edge)."""
    h, w = depth_hw.shape
    ui = np.clip(np.floor(uv_n2[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.floor(uv_n2[:, 1]).astype(int), 0, h - 1)
    z = depth_hw[vi, ui].astype(np.float64)
    box = np.ones((5, 5), np.uint8)
    span = cv2.dilate(depth_hw, box) - cv2.erode(depth_hw, box)  # a zero (invalid) neighbour makes a wide span
    ok = (z > 0) & (span[vi, ui] < DEPTH_EDGE * z)
    rays = np.c_[(uv_n2 - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(uv_n2))]
    xyz = (rays * z[:, None]) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    return xyz, ok


def gem(features_bchw: torch.Tensor, p: float = GEM_P) -> np.ndarray:
    """Generalized-mean pooling of an encoder's (non-negative) features to one unit vector (C,)."""
    g = features_bchw[0].float().clamp(min=1e-6).pow(p).mean((1, 2)).pow(1.0 / p)
    return (g / g.norm().clamp(min=1e-12)).cpu().numpy()
