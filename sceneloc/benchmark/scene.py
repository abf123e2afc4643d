"""One scene of the benchmark: build each method and localize the test frames, writing nothing of the report.

The serial run (:func:`sceneloc.benchmark.run.run_benchmark`) calls :func:`benchmark_scene` in turn; with
``--cluster`` each call is a Ray task (:mod:`sceneloc.benchmark.cluster`) whose :class:`SceneOutcome` comes
back to the driver, which scores and writes it the same way.
"""
from __future__ import annotations

import contextlib
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from sceneloc.benchmark.methods import MethodRun, SiftBuild, run_sceneloc, run_sift, sfm_map, sift_map_options
from sceneloc.benchmark.sift import SiftBaseline
from sceneloc.errors import InputError, warn
from sceneloc.network.model_file import model_file_problem
from sceneloc.scenes.detect import load_scene


@dataclass
class SceneOptions:
    """What one scene's build and queries need from the benchmark's options (picklable: Ray tasks get it)."""

    methods: tuple[str, ...]
    minutes: float | None
    iterations: int | None
    poses: str = "gt"
    models: Path | None = None
    device: str = "auto"
    sfm_mapper: str = "incremental"
    parallel: bool = False
    precision: str = "auto"
    refine: str = "auto"
    progress: bool = True
    threads: int | None = None  # sceneloc's training threads (None: all the process's cores)
    train_options: dict = field(default_factory=dict)  # more TrainConfig fields (checkpoint_minutes, ...)
    resume: bool = False  # continue sceneloc's training from its checkpoint where one exists


@dataclass
class SceneOutcome:
    """One scene's runs and notes, before anything is written (what a Ray task sends back)."""

    name: str
    root: Path
    runs: list[MethodRun]
    notes: list[str]
    sift_map: dict | None
    parallel_used: bool
    seconds: float


def _reusable(reuse_path: Path | None) -> bool:
    """Whether ``--models`` holds a complete model for the scene (by content); a warning line where its file is
    there but is not one (the scene is then trained)."""
    if reuse_path is None or not reuse_path.exists():
        return False
    why = model_file_problem(reuse_path)
    if why:
        warn(f"{reuse_path}: not reused, the scene is trained: {why}")
    return not why


def benchmark_scene(path: Path, scene_work: Path, model_path: Path, o: SceneOptions) -> SceneOutcome:
    """Build each method on one scene and localize its test frames; nothing of the report is written here.

    ``model_path``: where sceneloc's model is trained (its checkpoint beside it); ``scene_work``: the sift map
    and SfM folders."""
    t_scene = time.perf_counter()
    methods, poses, progress, models = o.methods, o.poses, o.progress, o.models
    notes: list[str] = []
    scene = load_scene(path)
    if not scene.test:
        raise InputError(f"{path}: no test frames (its test split is missing or empty)")
    if not scene.train and (models is None or "sift" in methods):
        raise InputError(f"{path}: no training frames (its training split is missing or empty)")
    scene_work.mkdir(parents=True, exist_ok=True)
    sfm_s = 0.0
    train_source: Path = scene.root
    sfm_dir = scene_work / "sfm_map"
    if poses == "sfm":
        shutil.rmtree(sfm_dir, ignore_errors=True)
        sfm_s, alignment = sfm_map(scene, sfm_dir, o.sfm_mapper, progress)
        train_source = sfm_dir
        err = (alignment or {}).get("center_error_m", {})
        notes.append(
            f"{scene.name}: SfM ({o.sfm_mapper}) of the training images took {sfm_s:.1f} s (included in both "
            f"methods' build time); after the sim3 alignment its training camera centres are "
            f"{100 * err.get('median', float('nan')):.2f} cm (median) / {100 * err.get('max', float('nan')):.2f} cm "
            "(max) from the ground truth")
    reuse_path = models / f"{scene.name}.pt" if models is not None else None
    trains = "sceneloc" in methods and not _reusable(reuse_path)
    sift_dir = scene_work / "sift_map"
    sift_options = None
    if "sift" in methods and poses == "gt":
        shutil.rmtree(sift_dir, ignore_errors=True)  # a fresh build, so its time is measured
        sift_options = sift_map_options(scene)
    # a scene without depth maps: sceneloc trains on the SIFT baseline's triangulation from the known poses,
    # built once for both and counted in both build times
    shared_s = None
    if trains and "sift" in methods and poses == "gt" and not scene.train_has_depth:
        shared_s = SiftBaseline.build(scene, sift_dir, progress=progress, map_options=sift_map_options(scene))[1]
        train_source, sfm_s = sift_dir, shared_s
        notes.append(f"{scene.name}: no depth maps; sceneloc trained on the SIFT baseline's points, "
                     f"triangulated from the training poses once ({shared_s:.1f} s, in both build times)")
    # the sift map builds on one core while sceneloc trains on the others (queries still run alone)
    side = SiftBuild(scene, sift_dir) if (o.parallel and trains and "sift" in methods and poses == "gt"
                                          and shared_s is None and SiftBuild.possible()) else None
    runs: list[MethodRun] = []
    with side or contextlib.nullcontext():
        for method in methods:
            if method == "sceneloc" and not trains:
                method_runs = run_sceneloc(scene, train_source, reuse_path, True, o.minutes, o.iterations, o.device,
                                           progress, precision=o.precision, refine=o.refine)
            elif method == "sceneloc":
                model_path.parent.mkdir(parents=True, exist_ok=True)
                method_runs = run_sceneloc(scene, train_source, model_path, False, o.minutes, o.iterations, o.device,
                                           progress, extra_build_s=sfm_s,
                                           threads=side.main_threads if side else o.threads,
                                           before_queries=side.wait if side else None, precision=o.precision,
                                           refine=o.refine, resume=o.resume, train_options=o.train_options)
                if side:
                    method_runs[0].notes.append(f"trained with {side.main_threads} thread(s) while the sift map "
                                                "was built on the remaining core")
            elif poses == "sfm":
                run = run_sift(scene, sfm_dir, True, progress, extra_build_s=sfm_s)
            elif shared_s is not None:
                run = run_sift(scene, sift_dir, True, progress, extra_build_s=shared_s)
            elif side:
                run = run_sift(scene, sift_dir, True, progress, extra_build_s=side.wait())
                run.notes.append("map built on one core while sceneloc trained on the other(s); build time "
                                 "includes loading the map")
            else:
                run = run_sift(scene, sift_dir, False, progress)
            if method != "sceneloc":
                method_runs = [run]
            for run in method_runs:
                notes += [f"{scene.name} {run.method}: {n}" for n in run.notes]
            runs += method_runs
    return SceneOutcome(scene.name, scene.root, runs, notes, sift_options, side is not None,
                        time.perf_counter() - t_scene)
