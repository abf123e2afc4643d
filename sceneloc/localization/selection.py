"""Scene selection: which of several scene models an image belongs to, and its pose there.

A folder of models (``<scene>.pt``, as ``sceneloc train-all`` and ``sceneloc benchmark`` write them) is one
place of many scenes. Per image: rank the scenes by the global descriptor each model keeps for its keyframes
(the best cosine similarity between the image's GeM descriptor, computed by that model's encoder, and its
keyframes'), then localize the image in the ``top_k`` best-ranked scenes and keep the scene whose pose is
verified (status ok) with the largest share of its network cells agreeing with it. None verified: "no scene". The descriptors only order the work;
the verified pose decides, so two rooms of one layout told apart only by their textures are still told
apart where their keyframes' corner matches are (benchmarks/bench_selection.py measures both).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sceneloc.errors import InputError
from sceneloc.localization.localizer import LocalizationResult, Localizer
from sceneloc.localization.queries import Query, prepare_query
from sceneloc.network.model_file import folder_model_files
from sceneloc.network.predict import predict_query
from sceneloc.runtime import one_blas_thread

DEFAULT_TOP_K = 3  # scenes whose pose is tried per image
# intrinsics that do not depend on the model: the image is read and prepared once for all scenes
_MODEL_FREE_SOURCES = ("given", "cli", "scene", "exif")


@dataclass
class SelectionResult:
    """One image's scene (None: no scene verified) and its result there; ``candidates`` are the scenes tried,
    best-ranked first, with their descriptor similarity and outcome."""

    result: LocalizationResult
    scene: str | None
    candidates: list[dict] = field(default_factory=list)
    time_ms_ranking: float = 0.0  # descriptors of every scene
    time_ms_total: float = 0.0  # ranking plus the poses in the top scenes

    @property
    def ok(self) -> bool:
        return self.scene is not None

    def to_dict(self) -> dict:
        d = self.result.to_dict()
        d.update({"scene": self.scene, "scene_candidates": self.candidates,
                  "time_ms_ranking": round(self.time_ms_ranking, 3), "time_ms_total": round(self.time_ms_total, 3)})
        return d


def model_files(models_dir: str | Path) -> dict[str, Path]:
    """``{scene name: model file}`` of the complete model files in a folder, checked by content
    (:func:`~sceneloc.network.model_file.folder_model_files`); a warning line for each other ``*.pt*`` file
    (a checkpoint, a truncated file, a validation copy), InputError where no model remains."""
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise InputError(f"{models_dir}: no such folder of models")
    return {p.stem: p for p in folder_model_files(models_dir)}


def _score(r: LocalizationResult) -> float:
    """How strongly a verified pose is supported, measured alike in every scene: the share of the scene's network
    cells that agree with it (filled for every ok pose, keyframe or network, by the localizer's verdict). One
    scene's keyframe inliers against another's network inliers compared two kinds of evidence."""
    return r.network_agreement / r.points if r.points else 0.0


class SceneSelector:
    """Every model of a folder loaded once (``**localizer_options`` as for :class:`Localizer`)."""

    def __init__(self, models_dir: str | Path, top_k: int = DEFAULT_TOP_K, **localizer_options):
        if top_k < 1:
            raise InputError(f"--top-scenes {top_k}: must be at least 1")
        self.models_dir = Path(models_dir)
        self.top_k = top_k
        self.localizers = {name: Localizer(path, **localizer_options)
                           for name, path in model_files(models_dir).items()}

    @property
    def scenes(self) -> list[str]:
        return list(self.localizers)

    def _prepared(self, loc: Localizer, image, name: str, query: Query | None):
        return prepare_query(image, loc.camera, loc.model.K, loc.model.train_size, name=name, query=query,
                             cache=loc._scene_cache, cameras=loc.map_cameras, lens=loc.lens)

    def rank(self, image: str | Path | np.ndarray, name: str | None = None,
             query: Query | None = None) -> tuple[list[tuple[str, float | None]], dict]:
        """Scenes by descriptor similarity, best first (models without keyframes last, similarity None), and the
        image as prepared where its intrinsics do not depend on the model (``{}`` otherwise)."""
        name = name or ("<array>" if isinstance(image, np.ndarray) else str(image))
        shared: dict = {}
        sims: list[tuple[str, float | None]] = []
        for scene, loc in self.localizers.items():
            kf = loc.model.keyframes
            if kf is None or not len(kf):
                sims.append((scene, None))
                continue
            if shared:
                rgb, K = shared["rgb"], shared["K"]
            else:
                q = self._prepared(loc, image, name, query)
                rgb, K = q.rgb, q.K
                if q.intrinsics_source in _MODEL_FREE_SOURCES:
                    shared = {"rgb": q.rgb, "K": q.K}
            with one_blas_thread():
                _, _, gem_c = predict_query(loc.model, rgb, K, int8=loc.precision == "int8", descriptor=True)
            sims.append((scene, float(np.max(kf.gem @ gem_c))))
        order = sorted(sims, key=lambda s: (s[1] is None, -(s[1] or 0.0)))
        return order, shared

    def localize(self, image: str | Path | np.ndarray, name: str | None = None,
                 query: Query | None = None) -> SelectionResult:
        """Pick the image's scene and localize it there (bad input: a failed result, as for ``Localizer``)."""
        t0 = time.perf_counter()
        name = name or ("<array>" if isinstance(image, np.ndarray) else str(image))
        try:
            order, shared = self.rank(image, name, query)
        except InputError as e:
            return SelectionResult(LocalizationResult(name, "failed", str(e), bad_input=True), None,
                                   time_ms_total=1000 * (time.perf_counter() - t0))
        t_rank = time.perf_counter()
        best: tuple[float, str, LocalizationResult] | None = None
        tried, reasons = [], []
        for scene, sim in order[:self.top_k]:
            loc = self.localizers[scene]
            r = loc.localize(shared["rgb"], K=shared["K"], name=name) if shared else \
                loc.localize(image, name=name, query=query)
            tried.append({"scene": scene, "similarity": None if sim is None else round(sim, 4), "status": r.status,
                          "inliers": (r.keyframe_inliers if r.refinement == "keyframes" else r.inliers) if r.ok else 0,
                          "agreement": round(_score(r), 4) if r.ok else 0.0})
            if r.ok and (best is None or _score(r) > best[0]):
                best = (_score(r), scene, r)
            elif not r.ok:
                reasons.append(f"{scene}: {r.reason}")
        t1 = time.perf_counter()
        if best is None:
            failed = LocalizationResult(name, "failed", "no scene: no pose verified in " + "; ".join(reasons),
                                        time_ms=1000 * (t1 - t0))
            return SelectionResult(failed, None, tried, 1000 * (t_rank - t0), 1000 * (t1 - t0))
        _, scene, r = best
        return SelectionResult(r, scene, tried, 1000 * (t_rank - t0), 1000 * (t1 - t0))
