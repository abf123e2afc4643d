"""The benchmark's two methods, built and queried the same way: sceneloc (train, localize) and sift.

With two or more cores, the sift map can be built in a separate process on one core while sceneloc trains
on the others (``SiftBuild``): sceneloc trains with one thread per core it has, and the sift map does not
wait for it. Queries always run alone, so their times are not shared with other work, and sceneloc's in a
fresh process of their own (``queries_in_child``), not in the one that trained.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sceneloc.benchmark.sift import SiftBaseline
from sceneloc.errors import InputError
from sceneloc.localization.lens import camera_for_size
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.queries import Query
from sceneloc.mapping.build import known_pose_options, map_images
from sceneloc.network.model_file import describe_model
from sceneloc.runtime import pinned, split_cores
from sceneloc.scenes.detect import load_scene
from sceneloc.scenes.sevenscenes import Scene
from sceneloc.training.trainer import checkpoint_path, train


@dataclass
class MethodRun:
    """Per-frame outcome of one method on one scene (test frames in scene order)."""

    method: str
    cam_from_world: list[np.ndarray | None] = field(default_factory=list)  # None = failed
    query_ms: list[float] = field(default_factory=list)
    build_s: float | None = None
    map_bytes: int | None = None
    notes: list[str] = field(default_factory=list)


# --- the two methods -------------------------------------------------------------------------------

def _localize_all(scene: Scene, run: MethodRun, localize_fn, progress: bool) -> None:
    """Localize every test frame; the time counted is the method's call (image decoding excluded)."""
    for frame in tqdm(scene.test, desc=f"benchmark: {scene.name} {run.method}", unit="frame", disable=not progress):
        image = scene.load_color(frame)
        t0 = time.perf_counter()
        status, cam_from_world = localize_fn(image)
        run.query_ms.append(1000 * (time.perf_counter() - t0))
        ok = status == "ok" and cam_from_world is not None and np.all(np.isfinite(cam_from_world))
        run.cam_from_world.append(np.asarray(cam_from_world, np.float64) if ok else None)


def run_sceneloc(scene: Scene, train_source: Path, model_path: Path, reuse: bool, minutes: float | None,
                 iterations: int | None, device: str, progress: bool, extra_build_s: float = 0.0,
                 threads: int | None = None, before_queries=None, precision: str = "auto",
                 refine: str = "auto", resume: bool = False, train_options: dict | None = None) -> list[MethodRun]:
    """Train (or reuse) a model, then localize every test frame. ``before_queries()`` runs between the two.

    Where the queries refine with keyframes, the network's own poses are scored too, as a second run
    ``sceneloc_network`` of the same model (only its queries cost time): the regressor stays visible behind the
    refinement."""
    run = MethodRun("sceneloc")
    if reuse:
        training = _model_meta(model_path).get("training") or {}
        secs = training.get("seconds")
        if isinstance(secs, (int, float)):
            run.build_s = float(secs) + extra_build_s
            run.notes.append(f"model reused from {model_path}; build time = the training time its file records")
        else:
            run.build_s = None
            run.notes.append(f"model reused from {model_path}; its file records no training time")
    else:
        t0 = time.perf_counter()
        resumed = resume and checkpoint_path(model_path).exists()
        result = train(train_source, model_path, minutes=minutes, iterations=iterations, device=device,
                       progress=progress, threads=threads, resume=resumed, **(train_options or {}))
        # resumed: the training's own seconds (they include the part before the interruption)
        run.build_s = (result.seconds if resumed else time.perf_counter() - t0) + extra_build_s
        if resumed:
            run.notes.append("training resumed from its checkpoint after the first attempt was interrupted")
    run.map_bytes = model_path.stat().st_size
    if before_queries is not None:
        before_queries()
    runs = queries_in_child(scene, model_path, device, precision, refine, progress)
    runs[0].notes[:0] = run.notes
    for r in runs:
        r.build_s, r.map_bytes = run.build_s, run.map_bytes
    return runs


def queries_in_child(scene: Scene, model_path: Path, device: str, precision: str, refine: str,
                     progress: bool) -> list[MethodRun]:
    """:func:`query_sceneloc` in a fresh process: a query's time is that of a process that only localizes, as a
    user's is, not of the one that trained. The models of 600 and 6,900 views of the default room took 40.0 and
    55.1 ms a query in the processes that trained them, 27.9 and 27.7 ms in a fresh one
    (docs/experiments/2026-12-21_scenes-of-real-size.md). A script that calls this (or ``sceneloc.benchmark``)
    must guard its top level with ``if __name__ == "__main__":``, as any multiprocessing "spawn" caller must: the
    child imports the script again."""
    ctx = mp.get_context("spawn")  # no fork of a process holding torch threads
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_query_child, args=(scene, str(model_path), device, precision, refine, progress,
                                                   torch.get_num_threads(), send), daemon=True)
    child.start()
    send.close()
    try:
        status, value = recv.recv()
    except EOFError:
        status, value = "error", f"the query process ended without a result (exit code {child.exitcode})"
    finally:
        child.join()
    if status == "input":
        raise InputError(value)
    if status != "ok":
        raise RuntimeError(f"querying {model_path} failed in its process:\n{value}")
    return [MethodRun(m, cam_from_world=poses, query_ms=times, notes=notes) for m, poses, times, notes in value]


def _query_child(scene: Scene, model_path: str, device: str, precision: str, refine: str, progress: bool,
                 threads: int, conn) -> None:
    """Child process of :func:`queries_in_child`: the runs' fields, or the error, through ``conn``."""
    try:
        torch.set_num_threads(threads)  # as the queries ran in the caller before (its report says so)
        runs = query_sceneloc(scene, Path(model_path), device, precision, refine, progress)
        conn.send(("ok", [(r.method, r.cam_from_world, r.query_ms, r.notes) for r in runs]))
    except InputError as e:
        conn.send(("input", str(e)))
    except BaseException:  # noqa: BLE001 - the parent raises it with this traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def query_sceneloc(scene: Scene, model_path: Path, device: str, precision: str = "auto",
                   refine: str = "auto", progress: bool = False) -> list[MethodRun]:
    """Localize every test frame with the model; where the queries use keyframes, the network alone too
    (``sceneloc_network``). Build time and map bytes are the caller's to fill."""
    run = MethodRun("sceneloc")
    localizer = Localizer(model_path, device=device, precision=precision, refine=refine)
    run.notes.append(f"queries with the encoder in {localizer.precision}")
    if localizer.refine != "none":
        kf = localizer.model.keyframes
        how = {"depth": "lifted with depth maps", "map+triangulation": "the map's points, else triangulated"}.get(
            kf.lift, "triangulated from the training poses")
        if localizer.refine == "keyframes":
            run.notes.append(f"poses refined with {kf.corner_kind.upper()} matches against the model's keyframes "
                             f"({how})")
        else:
            run.notes.append(f"the network's poses, checked by {kf.corner_kind.upper()} matches against the model's "
                             f"keyframes ({how}), theirs only where the network found none: training measured the "
                             f"keyframes as the less precise on this scene")
    else:
        run.notes.append("poses from the network alone (no keyframe refinement)")

    # the frames come with their scene's camera, as for sceneloc localize on a scene folder: the same policy then
    # takes them through the map's lens where the model was trained on an SfM map of them (queries.prepare_query)
    scene_camera = Query(scene.name, scene.root, scene.K, (scene.width, scene.height))
    lens = camera_for_size(localizer.map_cameras, scene.width, scene.height)
    if lens is not None and lens.distorted:
        run.notes.append(f"queries undistorted through the map's {lens.model} camera, as its training images were")

    def queries(loc: Localizer):
        def fn(image):
            r = loc.localize(image, query=scene_camera)
            return r.status, r.cam_from_world
        return fn

    _localize_all(scene, run, queries(localizer), progress)
    runs = [run]
    if localizer.refine != "none":
        alone = MethodRun("sceneloc_network",
                          notes=["the same model's network alone: its RANSAC pose, LM and Cauchy refinement; the "
                                 "keyframes only check it (trust), their time in the query's (map bytes: the whole "
                                 "file)"])
        _localize_all(scene, alone, queries(Localizer(model_path, device=device, precision=precision, refine="none")),
                      progress)
        runs.append(alone)
    return runs


def _model_meta(path: Path) -> dict:
    try:
        return describe_model(path)
    except Exception:  # noqa: BLE001 - metadata is optional here
        return {}


def sift_map_options(scene: Scene) -> dict:
    """The sift baseline's ``map_images`` options for a scene (its queries then use the same first octave):
    :func:`sceneloc.mapping.build.known_pose_options`."""
    return known_pose_options(scene.width, scene.height)


def run_sift(scene: Scene, map_dir: Path, prebuilt: bool, progress: bool, extra_build_s: float = 0.0) -> MethodRun:
    """``prebuilt``: map_dir already holds a map (``--poses sfm``, or built by ``SiftBuild``); its build time
    is then ``extra_build_s`` plus loading it."""
    run = MethodRun("sift")
    t0 = time.perf_counter()
    baseline = SiftBaseline(map_dir) if prebuilt else SiftBaseline.build(scene, map_dir, progress=progress,
                                                                         map_options=sift_map_options(scene))[0]
    run.build_s = time.perf_counter() - t0 + extra_build_s
    run.map_bytes = baseline.query_bytes()  # what a query needs, not the whole database (all keypoints)

    def fn(image):
        r = baseline.localize(image, scene.K)
        return r.status, r.cam_from_world

    _localize_all(scene, run, fn, progress)
    return run


def sfm_map(scene: Scene, map_dir: Path, mapper: str, progress: bool) -> tuple[float, dict | None]:
    """SfM of the training images aligned by sim3 to their ground-truth centres; returns (seconds, alignment)."""
    t0 = time.perf_counter()
    result = map_images(scene.root, map_dir, align_to=scene.root, mapper=mapper, progress=progress)
    return time.perf_counter() - t0, result.alignment




def _build_sift_child(scene_root: str, map_dir: str, cores: set[int], conn) -> None:
    """Child process: build the sift map on ``cores`` and send back its build seconds (or an error)."""
    try:
        os.sched_setaffinity(0, cores)  # pycolmap then uses as many threads as cores here (cpu_threads)

        scene = load_scene(scene_root)
        conn.send(("ok", SiftBaseline.build(scene, map_dir, progress=False, map_options=sift_map_options(scene))[1]))
    except BaseException as e:  # noqa: BLE001 - reported by the parent, with the file the message names
        conn.send(("error", f"{type(e).__name__}: {e}" if not isinstance(e, InputError) else str(e)))
    finally:
        conn.close()


class SiftBuild:
    """Builds a scene's sift map in a separate process on the last core while the caller works on the others.

    Use as a context manager around the caller's work: the caller runs pinned to the other cores until
    ``wait()``, which returns the build seconds and gives the caller all its cores back.
    ``SiftBuild.possible()`` says whether there are cores to split.
    """

    def __init__(self, scene: Scene, map_dir: Path):
        self.scene, self.map_dir = scene, Path(map_dir)
        self.cores = split_cores()
        self.process = None
        self.build_s: float | None = None
        self._pin = None

    @staticmethod
    def possible() -> bool:
        return split_cores() is not None

    @property
    def main_threads(self) -> int:
        """Threads for the caller's work while the build runs: one per core it keeps."""
        return len(self.cores[0])

    def __enter__(self) -> "SiftBuild":
        main, side = self.cores
        ctx = mp.get_context("spawn")  # no fork of a process holding torch threads
        self._conn, child = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_build_sift_child, args=(str(self.scene.root), str(self.map_dir), side, child),
                                   daemon=True)
        self.process.start()
        child.close()
        self._pin = pinned(main)
        self._pin.__enter__()
        return self

    def _unpin(self) -> None:
        if self._pin is not None:
            self._pin.__exit__(None, None, None)
            self._pin = None

    def __exit__(self, *exc) -> None:
        self._unpin()
        if self.process is not None and self.process.is_alive():
            self.process.terminate()  # only when the caller failed before waiting
            self.process.join()

    def wait(self) -> float:
        """Build seconds, once the child is done; a failed build raises InputError with its message."""
        if self.build_s is None:
            try:
                status, value = self._conn.recv()
            except EOFError:
                status, value = "error", "the build process ended without a result"
            self.process.join()
            self._unpin()
            if status != "ok":
                raise InputError(f"{self.map_dir}: building the sift map failed: {value}")
            self.build_s = float(value)
        return self.build_s
