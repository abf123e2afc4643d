"""``sceneloc benchmark``: sceneloc and the classic SIFT pipeline on the same scenes, scored the same way.

For each scene: build each method from the training split (sceneloc: train a model, or reuse one from
``--models``; sift: features + triangulation, see ``sceneloc.benchmark.sift``), localize every test frame and
score it against the ground truth. Outputs (see docs/formats/benchmark_report.md): ``report.json``,
``report.md``, ``poses_<scene>_<method>.txt``, ``frames_<scene>_<method>.csv`` and PNG plots.
"""
from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path

import torch

from sceneloc.benchmark.methods import MethodRun, SiftBuild, run_sceneloc, run_sift, sfm_map, sift_map_options
from sceneloc.benchmark.metrics import average, frame_errors, summarize
from sceneloc.benchmark.report import write_method_files, write_plots, write_report
from sceneloc.benchmark.sift import SiftBaseline
from sceneloc.errors import InputError
from sceneloc.runtime import cpu_threads, environment
from sceneloc.scenes.detect import list_scenes, load_scene
from sceneloc.scenes.synthetic import is_rendered, synth_scene

METHODS = ("sceneloc", "sift")
REPORT_VERSION = 1


# --- small helpers ---------------------------------------------------------------------------------


# --- outputs ---------------------------------------------------------------------------------------


# --- orchestration ---------------------------------------------------------------------------------

def prepare_synthetic(out: Path, frames: int, width: int, height: int, seed: int, progress: bool) -> Path:
    """The default synthetic scene in OUT/synthetic, rendered once and reused while its parameters match."""
    folder = out / "synthetic"
    if is_rendered(folder, seed=seed, frames_per_sequence=frames, train_sequences=2, test_sequences=1, width=width,
                   height=height):
        return folder
    return synth_scene(folder, frames=frames, train_seqs=2, test_seqs=1, width=width, height=height, seed=seed,
                       overwrite=True, progress=progress)


def select_scenes(data: Path, names: list[str] | None) -> list[Path]:
    paths = list_scenes(data)
    if not names:
        return paths
    by_name = {p.name: p for p in paths}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"{data}: no scene named {', '.join(missing)} (available: {', '.join(by_name)})")
    return [by_name[n] for n in names]


# Side by side on 2 cores, sceneloc would train on one: far less accurate in the same minutes, and the run was no
# shorter, since the SIFT map took longer on its core (docs/method.md, "Figures behind the code"). With 4 or more
# cores sceneloc keeps most of them.
PARALLEL_MIN_CORES = 4


def run_benchmark(data: str | Path | None = None, out: str | Path = "runs/benchmark", scenes: list[str] | None = None,
                  methods: tuple[str, ...] = METHODS, minutes: float | None = 10.0, iterations: int | None = None,
                  poses: str = "gt", models: str | Path | None = None, device: str = "auto", sfm_mapper: str = "incremental",
                  synthetic: bool = False, frames: int = 300, width: int = 640, height: int = 480, seed: int = 0,
                  progress: bool = True, parallel: bool | None = None, precision: str = "auto",
                  refine: str = "auto") -> dict:
    """Run the benchmark and write its outputs into ``out``; returns the report (as in report.json).

    ``data`` is a dataset root or one scene; None (or ``synthetic=True``) renders the default synthetic scene.
    ``poses="sfm"`` trains both methods on an SfM map of the training images (``sfm_mapper``: incremental or
    global; no ground-truth poses used for building), aligned by sim3 to the ground-truth camera centres so
    that scores are comparable. ``parallel``: build the sift map on one core while sceneloc trains on the
    others (``sceneloc.benchmark.methods.SiftBuild``); False runs them one after the other, each with all
    cores; None (auto) runs them side by side only with at least ``PARALLEL_MIN_CORES`` cores.
    ``precision`` is sceneloc's query encoder (``Localizer``: auto, int8 or fp32), ``refine`` its last step
    (``Localizer``: auto, keyframes or none).
    """
    if parallel is None:
        parallel = cpu_threads() >= PARALLEL_MIN_CORES
    methods = tuple(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise InputError(f"--methods: unknown method {', '.join(unknown) or '(none)'} (choose from {', '.join(METHODS)})")
    if poses not in ("gt", "sfm"):
        raise InputError(f"--poses must be gt or sfm, not {poses!r}")
    if minutes is None and iterations is None and "sceneloc" in methods and models is None:
        raise InputError("benchmark: give --minutes or --iterations for training sceneloc")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    if synthetic or data is None:
        data = prepare_synthetic(out, frames, width, height, seed, progress)
        timings["synthetic_scene"] = time.perf_counter() - t_start
    data = Path(data)
    scene_paths = select_scenes(data, scenes)
    models = Path(models) if models is not None else None
    if models is not None and not models.is_dir():
        raise InputError(f"{models}: --models must be a folder of <scene>.pt files")
    work = out / "work"
    env = environment(device)
    report: dict = {"version": REPORT_VERSION, "config": {
        "data": str(data), "scenes": [p.name for p in scene_paths], "methods": list(methods), "poses": poses,
        "minutes": minutes, "iterations": iterations, "models": str(models) if models else None, "device": device,
        "precision": precision, "refine": refine,
        "sfm_mapper": sfm_mapper if poses == "sfm" else None, "sift_map": {}},
        "scenes": {}, "average": {}, "environment": env, "notes": [], "plots": [], "timings_s": timings}
    parallel_used = False
    for path in scene_paths:
        t_scene = time.perf_counter()
        scene = load_scene(path)
        if not scene.test:
            raise InputError(f"{path}: no test frames (TestSplit.txt missing)")
        if not scene.train and (models is None or "sift" in methods):
            raise InputError(f"{path}: no training frames (TrainSplit.txt missing)")
        scene_work = work / scene.name
        scene_work.mkdir(parents=True, exist_ok=True)
        sfm_s = 0.0
        train_source: Path = scene.root
        sfm_dir = scene_work / "sfm_map"
        if poses == "sfm":
            shutil.rmtree(sfm_dir, ignore_errors=True)
            sfm_s, alignment = sfm_map(scene, sfm_dir, sfm_mapper, progress)
            train_source = sfm_dir
            err = (alignment or {}).get("center_error_m", {})
            report["notes"].append(
                f"{scene.name}: SfM ({sfm_mapper}) of the training images took {sfm_s:.1f} s (included in both "
                f"methods' build time); after the sim3 alignment its training camera centres are "
                f"{100 * err.get('median', float('nan')):.2f} cm (median) / {100 * err.get('max', float('nan')):.2f} cm "
                "(max) from the ground truth")
        reuse_path = models / f"{scene.name}.pt" if models is not None else None
        trains = "sceneloc" in methods and not (reuse_path is not None and reuse_path.exists())
        sift_dir = scene_work / "sift_map"
        if "sift" in methods and poses == "gt":
            shutil.rmtree(sift_dir, ignore_errors=True)  # a fresh build, so its time is measured
            report["config"]["sift_map"][scene.name] = sift_map_options(scene)
        # a scene without depth maps: sceneloc trains on the SIFT baseline's triangulation from the known poses,
        # built once for both and counted in both build times
        shared_s = None
        if trains and "sift" in methods and poses == "gt" and not scene.train_has_depth:
            shared_s = SiftBaseline.build(scene, sift_dir, progress=progress, map_options=sift_map_options(scene))[1]
            train_source, sfm_s = sift_dir, shared_s
            report["notes"].append(f"{scene.name}: no depth maps; sceneloc trained on the SIFT baseline's points, "
                                   f"triangulated from the training poses once ({shared_s:.1f} s, in both build times)")
        # the sift map builds on one core while sceneloc trains on the others (queries still run alone)
        side = SiftBuild(scene, sift_dir) if (parallel and trains and "sift" in methods and poses == "gt"
                                              and shared_s is None and SiftBuild.possible()) else None
        parallel_used = parallel_used or side is not None
        runs: list[MethodRun] = []
        with side or contextlib.nullcontext():
            for method in methods:
                if method == "sceneloc" and not trains:
                    method_runs = run_sceneloc(scene, train_source, reuse_path, True, minutes, iterations, device,
                                               progress, precision=precision, refine=refine)
                elif method == "sceneloc":
                    (out / "models").mkdir(exist_ok=True)
                    method_runs = run_sceneloc(scene, train_source, out / "models" / f"{scene.name}.pt", False,
                                               minutes, iterations, device, progress, extra_build_s=sfm_s,
                                               threads=side.main_threads if side else None,
                                               before_queries=side.wait if side else None, precision=precision,
                                               refine=refine)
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
                    report["notes"] += [f"{scene.name} {run.method}: {n}" for n in run.notes]
                runs += method_runs
        errors = {}
        report["scenes"][scene.name] = {}
        gt = [f.cam_from_world for f in scene.test]
        for run in runs:
            t_m, r_deg = frame_errors(run.cam_from_world, gt)
            errors[run.method] = (t_m, r_deg)
            report["scenes"][scene.name][run.method] = summarize(t_m, r_deg, run.query_ms, run.build_s, run.map_bytes)
            write_method_files(out, scene, run, t_m, r_deg)
        report["plots"] += write_plots(out, scene, runs, errors)
        timings[scene.name] = time.perf_counter() - t_scene
    for method in dict.fromkeys(m for by_method in report["scenes"].values() for m in by_method):
        report["average"][method] = average([report["scenes"][s][method] for s in report["scenes"]
                                             if method in report["scenes"][s]])
    timings["total"] = time.perf_counter() - t_start
    env["torch_threads"] = torch.get_num_threads()  # as the queries ran (training may have set it)
    env["parallel_build"] = parallel_used
    return write_report(out, report)
