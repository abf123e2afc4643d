"""The classic feature-matching relocalizer, as the benchmark's baseline (the Active Search / COLMAP way).

Map (``SiftBaseline.build``): SIFT features of the training images and a 3D model triangulated from the
training poses (``sceneloc.mapping.map_images(..., poses_from=scene)``: ``database.db`` holds keypoints and
descriptors, ``sfm/`` the COLMAP model), plus a small visual vocabulary for retrieval (``retrieval.npz``).

Query (``SiftBaseline.localize``):
1. SIFT features of the query (pycolmap, the map's extractor and options; see ``extraction_options``).
2. Retrieval: a bag of visual words over SIFT (k-means vocabulary of the training descriptors, tf-idf
   weights, cosine similarity); the ``top_k`` most similar training images. Pose-free: it uses only pixels.
3. 2D-3D matching: the query's descriptors against each retrieved image's descriptors that have a 3D point,
   exact nearest neighbours (``nearest_two``: one BLAS product per image) with Lowe's ratio test (per image,
   so that one 3D point seen in two retrieved images does not defeat the ratio test), duplicates merged.
4. RANSAC PnP + LM refinement (``sceneloc.pnp.solve_pose``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from sceneloc.errors import InputError
from sceneloc.files import atomic_path
from sceneloc.localization.pnp import solve_pose
from sceneloc.mapping.build import map_images
from sceneloc.runtime import cpu_threads, one_blas_thread

RETRIEVAL_FILE = "retrieval.npz"
VOCAB_WORDS = 512
VOCAB_SAMPLE = 120_000  # descriptors used to learn the vocabulary


@dataclass
class SiftResult:
    """Outcome of one query. ``cam_from_world`` is None unless ``status == "ok"``."""

    status: str  # "ok" or "failed"
    cam_from_world: np.ndarray | None
    time_ms: float
    num_features: int = 0
    num_matches: int = 0
    num_inliers: int = 0
    retrieved: list[str] = field(default_factory=list)
    reason: str = ""


def extraction_options(max_features: int = 8192, first_octave: int = -1) -> pycolmap.FeatureExtractionOptions:
    """The SIFT options of the query extractor: the map's (pycolmap defaults, as sceneloc.mapping.build uses them).

    ``first_octave`` -1 (COLMAP's default) starts from a 2x upsampled image; 0 from the image itself, about 3x
    faster. Query and map must agree: a query at 0 against a map at -1 kept a third of the query's features,
    and 26 of 300 test frames of the default synthetic scene failed (bad retrieval). ``SiftBaseline`` therefore
    takes the octave from the map's map.json.
    """
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = 1600  # as sceneloc.mapping.build extracts the map's features
    opts.sift.max_num_features = int(max_features)
    opts.sift.first_octave = int(first_octave)
    opts.num_threads = min(cpu_threads(), 4)
    return opts


# --- retrieval vocabulary ---------------------------------------------------------------------------

def kmeans(x_nd: np.ndarray, k: int, iterations: int = 12, seed: int = 0) -> np.ndarray:
    """Plain Lloyd k-means (BLAS distances); empty clusters are re-seeded from random samples."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x_nd, np.float32)
    k = min(k, len(x))
    centres = x[rng.choice(len(x), k, replace=False)].copy()
    for _ in range(iterations):
        labels = assign_words(x, centres)
        counts = np.bincount(labels, minlength=k)
        order = np.argsort(labels, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        sums = np.zeros_like(centres)
        nonempty = counts > 0
        sums[nonempty] = np.add.reduceat(x[order], starts[nonempty], axis=0)  # np.add.at is far slower
        empty = ~nonempty
        centres[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():
            centres[empty] = x[rng.choice(len(x), int(empty.sum()), replace=False)]
    return centres


def assign_words(x_nd: np.ndarray, centres_kd: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Index of the nearest centre of every row (squared L2 via one matrix product per chunk)."""
    x = np.asarray(x_nd, np.float32)
    c2 = np.einsum("ij,ij->i", centres_kd, centres_kd)
    out = np.empty(len(x), np.int64)
    for s in range(0, len(x), chunk):
        xs = x[s:s + chunk]
        d = c2[None, :] - 2.0 * xs @ centres_kd.T  # |x|^2 is constant per row: not needed for argmin
        out[s:s + chunk] = np.argmin(d, 1)
    return out


def nearest_two(query_nd: np.ndarray, train_md: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact two nearest train rows (L2) of every query row: indices (n, 2) and distances (n, 2), nearest first.

    One fused matrix product (torch's BLAS) and a top-2: it replaced OpenCV's BFMatcher.knnMatch, which took
    about 0.15 s per retrieved image (1900 descriptors against a 2300-feature query, 2-core CPU).
    """
    q = torch.from_numpy(np.ascontiguousarray(query_nd, dtype=np.float32))
    t = torch.from_numpy(np.ascontiguousarray(train_md, dtype=np.float32))
    part = torch.addmm((t * t).sum(1)[None, :], q, t.T, alpha=-2.0)  # |t|^2 - 2 q.t; + |q|^2 is per row
    vals, idx = torch.topk(part, k=2, dim=1, largest=False)  # sorted, nearest first
    return idx.numpy(), (vals + (q * q).sum(1, keepdim=True)).clamp_min(0).sqrt().numpy()


def bow_vector(words: np.ndarray, idf_k: np.ndarray) -> np.ndarray:
    """L2-normalised tf-idf histogram."""
    h = np.bincount(words, minlength=len(idf_k)).astype(np.float32) * idf_k
    n = np.linalg.norm(h)
    return h / n if n > 0 else h


# --- the baseline -----------------------------------------------------------------------------------

def map_bytes(map_dir: str | Path) -> int:
    """Bytes of what the baseline reads at query time: database.db, the sfm/ model and retrieval.npz."""
    map_dir = Path(map_dir)
    paths = [map_dir / "database.db", map_dir / RETRIEVAL_FILE, *sorted((map_dir / "sfm").rglob("*"))]
    return int(sum(p.stat().st_size for p in paths if p.is_file()))


class SiftBaseline:
    """SIFT + retrieval + 2D-3D matching + RANSAC PnP, loaded from a map folder (see module docstring)."""

    def __init__(self, map_dir: str | Path, top_k: int = 5, ratio: float = 0.8, threshold_px: float = 8.0,
                 max_features: int = 8192, first_octave: int | None = None):
        self.map_dir = Path(map_dir)
        if first_octave is None:  # the map's own (map.json), so that query and map features are alike
            first_octave = _map_options(self.map_dir).get("first_octave", -1)
        self.top_k, self.ratio, self.threshold_px = top_k, ratio, threshold_px
        db_path, sfm_path = self.map_dir / "database.db", self.map_dir / "sfm"
        for p in (db_path, sfm_path):
            if not p.exists():
                raise InputError(f"{p}: missing (not a map folder of sceneloc map / SiftBaseline.build)")
        try:
            rec = pycolmap.Reconstruction(str(sfm_path))
        except Exception as e:  # noqa: BLE001 - pycolmap raises bare RuntimeErrors
            raise InputError(f"{sfm_path}: cannot read the COLMAP model ({e})") from None
        self.names: list[str] = []
        self.desc: list[np.ndarray] = []  # per training image: uint8 (m, 128) of its keypoints with a 3D point
        self.xyz: list[np.ndarray] = []  # (m, 3) world points of those keypoints
        self.point_ids: list[np.ndarray] = []  # (m,) their COLMAP point3D ids
        db_ids: list[int] = []
        db = pycolmap.Database.open(str(db_path))
        try:
            for image in sorted(rec.images.values(), key=lambda im: im.name):
                if not image.has_pose:
                    continue
                db_image = db.read_image_with_name(image.name)
                d = np.asarray(db.read_descriptors(db_image.image_id).data)
                if len(d) != image.num_points2D():
                    raise InputError(f"{db_path}: {image.name} has {len(d)} descriptors but the model "
                                     f"{sfm_path} has {image.num_points2D()} keypoints (database and model differ)")
                idx = np.array(image.get_observation_point2D_idxs(), dtype=np.int64)
                points2D = image.points2D
                self.names.append(image.name)
                self.desc.append(np.ascontiguousarray(d[idx]))
                pids = np.array([points2D[i].point3D_id for i in idx], np.int64)
                self.point_ids.append(pids)
                self.xyz.append(np.array([rec.points3D[p].xyz for p in pids], np.float64).reshape(-1, 3))
                db_ids.append(db_image.image_id)
            if not self.names:
                raise InputError(f"{sfm_path}: the model has no registered images")
            # Retrieval works on all of an image's descriptors (also those without a 3D point). They are read
            # image by image, never all at once: 600 images hold about a gigabyte of float descriptors.
            self.vocab = self._vocabulary(db, db_ids)
            words = [assign_words(np.asarray(db.read_descriptors(i).data, np.float32), self.vocab) for i in db_ids]
        finally:
            db.close()
        df = np.zeros(len(self.vocab))
        for w in words:
            df[np.unique(w)] += 1
        self.idf = np.log((len(words) + 1) / (df + 1)).astype(np.float32)
        self.bow = np.stack([bow_vector(w, self.idf) for w in words])
        self.max_features, self.first_octave = max_features, first_octave
        self._extractors: dict[int, pycolmap.FeatureExtractor] = {}

    def _vocabulary(self, db, db_ids: list[int]) -> np.ndarray:
        """The map's vocabulary (retrieval.npz), learnt from a sample of its descriptors on first use."""
        path = self.map_dir / RETRIEVAL_FILE
        if path.exists():
            with np.load(path) as z:
                return z["vocab"].astype(np.float32)
        rng = np.random.default_rng(0)
        per_image = max(1, VOCAB_SAMPLE // len(db_ids))
        sample = []
        for i in db_ids:
            d = np.asarray(db.read_descriptors(i).data)
            sample.append(d[rng.choice(len(d), min(per_image, len(d)), replace=False)] if len(d) else d)
        x = np.concatenate(sample).astype(np.float32)
        vocab = kmeans(x, min(VOCAB_WORDS, max(1, len(x) // 4)), seed=0)
        _save_npz(path, vocab=vocab)
        return vocab

    @classmethod
    def build(cls, scene, out_dir: str | Path, progress: bool = True, map_options: dict | None = None,
              **kwargs) -> tuple["SiftBaseline", float]:
        """Extract, triangulate from the scene's training poses and index; returns (baseline, build seconds).
        ``map_options`` go to ``map_images`` (e.g. ``first_octave``); queries use the map's first octave."""
        out_dir = Path(out_dir)
        t0 = time.perf_counter()
        if not ((out_dir / "sfm").exists() and (out_dir / "database.db").exists()):
            map_images(scene.root, out_dir, poses_from=scene.root, progress=progress, **(map_options or {}))
        baseline = cls(out_dir, **kwargs)  # builds retrieval.npz on first load
        return baseline, time.perf_counter() - t0

    def query_bytes(self) -> int:
        """Bytes of the data a query uses: descriptors (uint8) and points (float32 xyz, int32 ids) of the
        keypoints with a 3D point, the images' retrieval vectors and the vocabulary. A deployed baseline
        needs no more; the files it is read from (``map_bytes``) also hold every unused keypoint."""
        per_point = sum(d.nbytes + len(d) * (12 + 4) for d in self.desc)
        return int(per_point + self.bow.astype(np.float32).nbytes + self.vocab.astype(np.float32).nbytes
                   + self.idf.nbytes)

    def extractor(self) -> pycolmap.FeatureExtractor:
        """The query extractor (created on first use, then kept)."""
        octave = self.first_octave
        if octave not in self._extractors:
            self._extractors[octave] = pycolmap.FeatureExtractor.create(extraction_options(self.max_features, octave))
        return self._extractors[octave]

    def retrieve(self, words: np.ndarray) -> list[int]:
        q = bow_vector(words, self.idf)
        sims = self.bow @ q
        k = min(self.top_k, len(sims))
        top = np.argpartition(-sims, k - 1)[:k]
        return [int(i) for i in top[np.argsort(-sims[top])]]

    def localize(self, image: np.ndarray, K: np.ndarray) -> SiftResult:
        """Pose of one RGB (or grayscale) uint8 image with intrinsics K (pixel centres at +0.5, as COLMAP)."""
        # as for sceneloc's queries (sceneloc/runtime.py): faster with BLAS on one thread (docs/method.md, "Figures behind the code")
        with one_blas_thread():
            return self._localize(image, K)

    def _localize(self, image: np.ndarray, K: np.ndarray) -> SiftResult:
        t0 = time.perf_counter()
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        kps, descs = self.extractor().extract_from_uint8_array(np.ascontiguousarray(gray))
        qd = np.asarray(descs.data).astype(np.float32)
        quv = np.array([[k.x, k.y] for k in kps], np.float64).reshape(-1, 2)
        if len(qd) < 4:
            return SiftResult("failed", None, 1000 * (time.perf_counter() - t0), len(qd), reason="too few features")
        retrieved = self.retrieve(assign_words(qd, self.vocab))
        uv, xyz = [], []
        seen: set[tuple[int, int]] = set()
        for i in retrieved:
            if len(self.desc[i]) < 2:
                continue
            idx_n2, dist_n2 = nearest_two(qd, self.desc[i])
            for q in np.flatnonzero(dist_n2[:, 0] < self.ratio * dist_n2[:, 1]):
                t = idx_n2[q, 0]
                key = (int(q), int(self.point_ids[i][t]))  # one point, two retrieved views
                if key in seen:
                    continue
                seen.add(key)
                uv.append(quv[q])
                xyz.append(self.xyz[i][t])
        names = [self.names[i] for i in retrieved]
        if len(uv) < 4:
            return SiftResult("failed", None, 1000 * (time.perf_counter() - t0), len(qd), len(uv), 0, names,
                              f"only {len(uv)} matches")
        res = solve_pose(np.array(uv), np.array(xyz), K, threshold_px=self.threshold_px)
        ms = 1000 * (time.perf_counter() - t0)
        if not res.ok:
            return SiftResult("failed", None, ms, len(qd), len(uv), res.num_inliers, names, res.reason)
        return SiftResult("ok", res.cam_from_world, ms, len(qd), len(uv), res.num_inliers, names)


def _map_options(map_dir: Path) -> dict:
    """The ``options`` of a map folder's map.json ({} where there is none, e.g. a bare COLMAP folder)."""
    try:
        return dict(json.loads((map_dir / "map.json").read_text()).get("options") or {})
    except (OSError, ValueError, AttributeError):
        return {}


def _save_npz(path: Path, **arrays) -> None:
    """Write an .npz atomically (temp file + rename)."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def describe(map_dir: str | Path) -> dict:
    """A summary of a baseline map folder (for logs)."""
    b = SiftBaseline(map_dir)
    return {"images": len(b.names), "points_observed": int(sum(len(x) for x in b.xyz)),
            "vocabulary_words": int(len(b.vocab)), "query_bytes": b.query_bytes(), "map_bytes": map_bytes(map_dir)}
