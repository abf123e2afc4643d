"""``sceneloc benchmark``: sceneloc and the classic SIFT pipeline on the same scenes, scored the same way.

For each scene: build each method from the training split (sceneloc: train a model, or reuse one from
``--models``; sift: features + triangulation, see ``sceneloc.benchmark.sift``), localize every test frame and
score it against the ground truth. Outputs (see docs/formats/benchmark_report.md): ``report.json``,
``report.md``, ``poses_<scene>_<method>.txt``, ``frames_<scene>_<method>.csv`` and PNG plots.
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from sceneloc.benchmark.cluster import run_scenes
from sceneloc.benchmark.metrics import average, frame_errors, summarize
from sceneloc.benchmark.report import write_method_files, write_plots, write_report
from sceneloc.benchmark.scene import SceneOptions, SceneOutcome, benchmark_scene
from sceneloc.errors import InputError
from sceneloc.files import write_bytes_atomic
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
                  methods: tuple[str, ...] = METHODS, minutes: float | str | None = "auto", iterations: int | None = None,
                  poses: str = "gt", models: str | Path | None = None, device: str = "auto", sfm_mapper: str = "incremental",
                  synthetic: bool = False, frames: int = 300, width: int = 640, height: int = 480, seed: int = 0,
                  progress: bool = True, parallel: bool | None = None, precision: str = "auto",
                  refine: str = "auto", cluster: str | None = None, cores_per_scene: int | None = None,
                  train_options: dict | None = None) -> dict:
    """Run the benchmark and write its outputs into ``out``; returns the report (as in report.json).

    ``data`` is a dataset root or one scene; None (or ``synthetic=True``) renders the default synthetic scene.
    ``poses="sfm"`` trains both methods on an SfM map of the training images (``sfm_mapper``: incremental or
    global; no ground-truth poses used for building), aligned by sim3 to the ground-truth camera centres so
    that scores are comparable. ``parallel``: build the sift map on one core while sceneloc trains on the
    others (``sceneloc.benchmark.methods.SiftBuild``); False runs them one after the other, each with all
    cores; None (auto) runs them side by side only with at least ``PARALLEL_MIN_CORES`` cores.
    ``precision`` is sceneloc's query encoder (``Localizer``: auto, int8 or fp32), ``refine`` its last step
    (``Localizer``: auto, keyframes or none). ``cluster`` (``auto``, ``local`` or a Ray address) runs each scene
    as a Ray task of ``cores_per_scene`` cores (:mod:`sceneloc.benchmark.cluster`); a scene that fails there is
    listed in ``failed_scenes`` with its reason and the others are reported. ``train_options``: more
    TrainConfig fields for sceneloc's training.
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
    report = new_report(data, scene_paths, methods, poses, minutes, iterations, models, device, precision, refine,
                        sfm_mapper, timings)
    options = SceneOptions(methods=methods, minutes=minutes, iterations=iterations, poses=poses, models=models,
                           device=device, sfm_mapper=sfm_mapper, parallel=parallel, precision=precision,
                           refine=refine, progress=progress, train_options=dict(train_options or {}))
    parallel_used = False
    if cluster is not None:
        done, failed, info = run_scenes(scene_paths, work, options, cluster, cores_per_scene, progress)
        report["config"]["cluster"] = info
        for path in scene_paths:  # in the order of a serial run
            if path.name in failed:
                report["failed_scenes"][path.name] = failed[path.name]
                report["notes"].append(f"{path.name}: failed: {failed[path.name]}")
                continue
            outcome, model = done[path.name]
            if model is not None:
                write_bytes_atomic(out / "models" / f"{path.name}.pt", model)
            record_scene(out, report, outcome)
        return finish_report(out, report, t_start, parallel_used)
    for path in scene_paths:
        outcome = benchmark_scene(path, work / path.name, out / "models" / f"{path.name}.pt", options)
        parallel_used = parallel_used or outcome.parallel_used
        record_scene(out, report, outcome)
    return finish_report(out, report, t_start, parallel_used)


def finish_report(out: Path, report: dict, t_start: float, parallel_used: bool) -> dict:
    """Averages over the scenes, total time and the environment as the queries ran; writes the report."""
    for method in dict.fromkeys(m for by_method in report["scenes"].values() for m in by_method):
        report["average"][method] = average([report["scenes"][s][method] for s in report["scenes"]
                                             if method in report["scenes"][s]])
    report["timings_s"]["total"] = time.perf_counter() - t_start
    report["environment"]["torch_threads"] = torch.get_num_threads()  # as the queries ran (training may have set it)
    report["environment"]["parallel_build"] = parallel_used
    return write_report(out, report)


def new_report(data: Path, scene_paths: list[Path], methods, poses, minutes, iterations, models, device, precision,
               refine, sfm_mapper, timings: dict) -> dict:
    return {"version": REPORT_VERSION, "config": {
        "data": str(data), "scenes": [p.name for p in scene_paths], "methods": list(methods), "poses": poses,
        "minutes": minutes, "iterations": iterations, "models": str(models) if models else None, "device": device,
        "precision": precision, "refine": refine,
        "sfm_mapper": sfm_mapper if poses == "sfm" else None, "sift_map": {}, "cluster": None},
        "scenes": {}, "average": {}, "environment": environment(device), "notes": [], "plots": [], "timings_s": timings,
        "failed_scenes": {}}


def record_scene(out: Path, report: dict, outcome: SceneOutcome) -> None:
    """Score a scene's runs against its ground truth, write its pose files and plots, fill the report."""
    scene = load_scene(outcome.root)
    report["notes"] += outcome.notes
    if outcome.sift_map is not None:
        report["config"]["sift_map"][scene.name] = outcome.sift_map
    split = scene.summary().get("split")
    if split:  # a split made by a rule (TUM RGB-D time blocks): written down with the results
        report["config"].setdefault("splits", {})[scene.name] = split
    errors = {}
    report["scenes"][scene.name] = {}
    gt = [f.cam_from_world for f in scene.test]
    for run in outcome.runs:
        t_m, r_deg = frame_errors(run.cam_from_world, gt)
        errors[run.method] = (t_m, r_deg)
        report["scenes"][scene.name][run.method] = summarize(t_m, r_deg, run.query_ms, run.build_s, run.map_bytes)
        write_method_files(out, scene, run, t_m, r_deg)
    report["plots"] += write_plots(out, scene, outcome.runs, errors)
    report["timings_s"][scene.name] = outcome.seconds
