"""The benchmark's outputs (docs/formats/benchmark_report.md): ``report.md``, per-method pose and error files,
and the PNG plots (error curves and top views of the trajectories)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sceneloc.benchmark.methods import MethodRun
from sceneloc.benchmark.metrics import BUCKETS, json_safe
from sceneloc.benchmark.plots import cumulative_plot, horizontal_axes, top_view, write_png
from sceneloc.files import write_text_atomic
from sceneloc.geometry import camera_center, invert_rigid, quat_wxyz_from_matrix
from sceneloc.scenes.sevenscenes import Scene
from sceneloc.scenes.tum import format_tum_line

# BGR, fixed across plots: blue, light blue (the same model's network alone), orange
METHOD_COLOURS = {"sceneloc": (200, 90, 20), "sceneloc_network": (235, 190, 130), "sift": (30, 120, 230)}


def frame_file_name(scene: Scene, frame) -> str:
    """A frame's name in result files: its colour image's path relative to the scene (the field's habit)."""
    return frame.color_path.relative_to(scene.root).as_posix()


def format_pose_line(name: str, cam_from_world: np.ndarray) -> str:
    """``name qw qx qy qz tx ty tz`` (world-to-camera), as ACE and hloc write results."""
    q = quat_wxyz_from_matrix(cam_from_world[:3, :3])
    t = cam_from_world[:3, 3]
    return f"{name} " + " ".join(f"{v:.9g}" for v in (*q, *t))


def write_method_files(out: Path, scene: Scene, run: MethodRun, t_m: np.ndarray, r_deg: np.ndarray) -> None:
    lines = [format_pose_line(frame_file_name(scene, f), T)
             for f, T in zip(scene.test, run.cam_from_world) if T is not None]
    write_text_atomic(out / f"poses_{scene.name}_{run.method}.txt", "".join(line + "\n" for line in lines))
    if scene.test and all(f.timestamp is not None for f in scene.test):  # TUM RGB-D: the trajectory, as evo reads it
        tum = [format_tum_line(f.timestamp, invert_rigid(T)) for f, T in zip(scene.test, run.cam_from_world)
               if T is not None]
        write_text_atomic(out / f"poses_{scene.name}_{run.method}.tum.txt", "".join(line + "\n" for line in tum))
    rows = ["name,status,t_err_m,r_err_deg,query_ms"]
    for f, T, t, r, ms in zip(scene.test, run.cam_from_world, t_m, r_deg, run.query_ms):
        ok = T is not None
        rows.append(f"{frame_file_name(scene, f)},{'ok' if ok else 'failed'},"
                    f"{t:.6g},{r:.6g},{ms:.2f}" if ok else f"{frame_file_name(scene, f)},failed,inf,inf,{ms:.2f}")
    write_text_atomic(out / f"frames_{scene.name}_{run.method}.csv", "\n".join(rows) + "\n")


def write_plots(out: Path, scene: Scene, runs: list[MethodRun], errors: dict[str, tuple[np.ndarray, np.ndarray]]) -> list[str]:
    written = []
    t_cm = {m: e[0] * 100 for m, e in errors.items()}
    r_deg = {m: e[1] for m, e in errors.items()}
    for kind, errs, label, xmax in (("translation", t_cm, "translation error (cm)", 20.0),
                                    ("rotation", r_deg, "rotation error (deg)", 10.0)):
        name = f"cdf_{kind}_{scene.name}.png"
        write_png(out / name, cumulative_plot(errs, xmax, label, f"{scene.name}: {kind} error, cumulative",
                                              colours=METHOD_COLOURS))
        written.append(name)
    gt = np.array([camera_center(f.cam_from_world) for f in scene.test])
    a, b = horizontal_axes(np.array([camera_center(f.cam_from_world) for f in scene.train + scene.test]))
    est = {}
    for run in runs:
        est[run.method] = np.array([camera_center(T)[[a, b]] if T is not None else [np.nan, np.nan]
                                    for T in run.cam_from_world]).reshape(-1, 2)
    name = f"topview_{scene.name}.png"
    write_png(out / name, top_view(gt[:, [a, b]], est, f"{scene.name}: test camera centres, top view",
                                   axes_names=("xyz"[a], "xyz"[b]), colours=METHOD_COLOURS))
    written.append(name)
    return written


def _cell(v, scale: float = 1.0, digits: int = 1) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v * scale:.{digits}f}"


def report_markdown(report: dict) -> str:
    cfg = report["config"]
    lines = ["# sceneloc benchmark", "",
             f"Data: `{cfg['data']}`; training poses: {cfg['poses']}"
             + (f" ({cfg['sfm_mapper']} SfM, sim3-aligned to the ground truth)" if cfg["poses"] == "sfm" else "")
             + (f"; sceneloc budget: {cfg['minutes']}" + ("" if cfg["minutes"] == "auto" else " min") + (f" / {cfg['iterations']} iterations"
                                                              if cfg.get("iterations") else "")
                if "sceneloc" in cfg["methods"] else "")
             + f"; device: {report['environment']['device']}.", "",
             "Accuracy = % of test frames within both thresholds; failures count as failures (infinite error). "
             "Median errors over all test frames (inf when more than half failed). Query time per frame; "
             "build = training (sceneloc) or feature extraction + triangulation + vocabulary (sift); "
             "map = bytes needed at query time; wrong ok = poses reported ok but more than 25 cm or 10° off.", "",
             "| scene | method | frames | localized | 2cm/2° | 5cm/5° | 10cm/10° | median t (cm) | median r (°) "
             "| query ms (median) | query ms (p90) | build (s) | map (MB) | wrong ok |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def row(scene: str, method: str, e: dict) -> str:
        return (f"| {scene} | {method} | {_cell(e['frames'], digits=0)} | {_cell(e['localized'], digits=0)} | "
                + " | ".join(_cell(e[b[2]], 100) for b in BUCKETS)
                + f" | {_cell(e['median_t_m'], 100, 2)} | {_cell(e['median_r_deg'], 1, 2)} | "
                f"{_cell(e['query_ms_median'])} | {_cell(e['query_ms_p90'])} | {_cell(e['build_s'])} | "
                f"{_cell(e['map_bytes'], 1e-6, 2)} | {_cell(e.get('wrong_ok'), digits=0)} |")

    for scene, by_method in report["scenes"].items():
        for method, e in by_method.items():
            lines.append(row(scene, method, e))
    for method, e in report["average"].items():
        n = len(report["scenes"])
        lines.append(row(f"**average ({n} scene{'s' if n != 1 else ''})**", method, e))
    for scene, split in (cfg.get("splits") or {}).items():
        blocks = "; ".join(f"frames {b['first']}-{b['last']} ({b['t_first']:.3f}-{b['t_last']:.3f} s)"
                           for b in split.get("test_blocks", []))
        named = ", ".join(split.get("test_sequences", []))
        lines += ["", f"Split of {scene}: {split['rule']}" + (f"; test {blocks}" if blocks else "")
                  + (f"; test sequences {named}" if named else "")
                  + f" ({split['train_frames']} train / {split['test_frames']} test frames)."]
    if report.get("failed_scenes"):
        lines += ["", "Failed scenes (not in the averages):"] + [f"- {k}: {v}" for k, v in report["failed_scenes"].items()]
    if (report["config"].get("cluster") or {}).get("address"):
        c = report["config"]["cluster"]
        lines += ["", f"Ray cluster {c['address']}: {c['nodes']} node(s), {c['cpus']} cores, "
                      f"{c['cores_per_scene']} per scene."]
    if report.get("notes"):
        lines += ["", "Notes:"] + [f"- {n}" for n in report["notes"]]
    env = report["environment"]
    t = report.get("timings_s") or {}
    if t:
        lines += ["", "Wall-clock time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items())]
    lines += ["", "Environment: " + ", ".join(f"{k} {v}" for k, v in env.items() if v is not None), "",
              "Plots: " + ", ".join(f"[{p}]({p})" for p in report.get("plots", [])), ""]
    return "\n".join(lines)


def write_report(out: Path, report: dict) -> dict:
    """``report.json`` and ``report.md`` (atomically); returns the report as written to the JSON file."""
    safe = json_safe(report)
    write_text_atomic(out / "report.json", json.dumps(safe, indent=2) + "\n")
    write_text_atomic(out / "report.md", report_markdown(report))
    return safe
