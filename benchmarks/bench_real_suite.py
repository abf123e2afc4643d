"""The standing real-data suite: ``sceneloc benchmark`` with the defaults on every real scene with ground truth.

Each scene folder under DATA that a reader takes (7-Scenes, 12-Scenes, Cambridge, TUM RGB-D layouts) and that
has enough training views runs as its own ``python -m sceneloc benchmark SCENE --out OUT/SCENE`` process, so
sceneloc (with its keyframes), the network alone and the SIFT baseline are measured in the same run, on the
same frames, with nothing but the defaults. The suite then scores every method at the scene's own thresholds
(:data:`THRESHOLDS`: an object of a few centimetres is held to 1 cm / 1°, a room or a street to 5 cm / 5°) from
the benchmark's per-frame files, and writes:

- the result JSON (benchmarks/README.md), one entry per scene and method, with the training's stop reason and
  the views its check left out;
- ``OUT/suite.md``, the table that goes into docs/results.md (``--docs`` replaces the marked section there);
- ``OUT/suite_recall.png``, recall at each scene's thresholds per method.

Run it before and after every change to a training or localization default (CONTRIBUTING.md):

    python benchmarks/bench_real_suite.py ../shared/data --out runs/suite
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from sceneloc.benchmark.plots import Axes, write_png
from sceneloc.benchmark.report import METHOD_COLOURS
from sceneloc.errors import InputError
from sceneloc.files import write_text_atomic
from sceneloc.network.model_file import read_model_payload
from sceneloc.runtime import environment
from sceneloc.scenes.detect import list_scenes, load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

METHODS = ("sceneloc", "sceneloc_network", "sift")
MIN_TRAIN_VIEWS = 8  # fewer cannot train a network (7scenes_stairs_sample has 6); such folders are named and skipped
SECTION_START, SECTION_END = "<!-- real-suite:start -->", "<!-- real-suite:end -->"


@dataclass(frozen=True)
class Thresholds:
    """What counts as right, and as a confident wrong pose, in one scene (metres, degrees)."""

    right_t_m: float = 0.05
    right_r_deg: float = 5.0
    wrong_t_m: float = 0.25
    wrong_r_deg: float = 10.0

    def label(self) -> str:
        return f"{100 * self.right_t_m:g}cm/{self.right_r_deg:g}°"


# issue 32's targets: the dinosaur (about 7 cm across) at 1 cm / 1°, TUM and Strecha at 5 cm / 5°; a pose ok but
# more than 5 cm / 5° off is wrong on the dinosaur and TUM (their right poses are millimetres off), 25 cm / 10°
# elsewhere. Scenes not named here get the defaults.
THRESHOLDS = {
    "tum_fr1_rpy": Thresholds(0.05, 5.0, 0.05, 5.0),
    "dino_ring": Thresholds(0.01, 1.0, 0.05, 5.0),
    "strecha_fountain": Thresholds(),
    "strecha_entry": Thresholds(),
}


def suite_scenes(data: Path, names: list[str] | None) -> tuple[list[Path], dict[str, str]]:
    """The scene folders to run, and those skipped with why."""
    skipped: dict[str, str] = {}
    found = []
    for path in list_scenes(data):
        if names and path.name not in names:
            continue
        try:
            scene = load_scene(path)
        except InputError as e:
            skipped[path.name] = str(e)
            continue
        if len(scene.train) < MIN_TRAIN_VIEWS or not scene.test:
            skipped[path.name] = (f"{len(scene.train)} training and {len(scene.test)} test views "
                                  f"(at least {MIN_TRAIN_VIEWS} and 1 needed)")
            continue
        found.append(path)
    missing = sorted(set(names or []) - {p.name for p in found} - set(skipped))
    if missing:
        raise InputError(f"{data}: no scene folder named {', '.join(missing)}")
    return found, skipped


def read_frames(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation m, rotation deg, query ms) per test frame from a benchmark ``frames_*.csv`` (failed: inf)."""
    t, r, ms = [], [], []
    with path.open() as f:
        for row in csv.DictReader(f):
            t.append(float(row["t_err_m"]))
            r.append(float(row["r_err_deg"]))
            ms.append(float(row["query_ms"]))
    return np.array(t), np.array(r), np.array(ms)


def score(t_m: np.ndarray, r_deg: np.ndarray, thr: Thresholds) -> dict:
    """Recall at the scene's thresholds, medians over all frames (failures infinite) and wrong ok poses."""
    ok = np.isfinite(t_m)
    right = ok & (t_m <= thr.right_t_m) & (r_deg <= thr.right_r_deg)
    wrong = ok & ((t_m > thr.wrong_t_m) | (r_deg > thr.wrong_r_deg))
    return {"frames": int(len(t_m)), "localized": int(ok.sum()), "recall": float(right.mean()) if len(t_m) else 0.0,
            "median_t_m": float(np.median(t_m)) if len(t_m) else math.inf,
            "median_r_deg": float(np.median(r_deg)) if len(t_m) else math.inf, "wrong_ok": int(wrong.sum())}


def training_summary(model_path: Path) -> dict:
    """What the model file says of its build: stop reason, minutes, views left out by the view check."""
    if not model_path.exists():
        return {}
    meta = read_model_payload(model_path)["meta"]
    tr = meta.get("training", {})
    auto = tr.get("auto") or {}
    check = tr.get("view_check") or {}
    return {"seconds": tr.get("seconds"), "frames": tr.get("frames"), "stop": auto.get("stop"),
            "cycle_minutes": auto.get("cycle_minutes"), "excluded_views": len(check.get("excluded") or []),
            "scale": meta.get("scale")}


def run_scene(path: Path, out: Path, extra: list[str], progress: bool) -> tuple[int, float, str]:
    """``sceneloc benchmark`` on one scene in its own process: (exit code, seconds, last lines of stderr)."""
    cmd = [sys.executable, "-m", "sceneloc", "benchmark", str(path), "--out", str(out), *extra]
    if not progress:
        cmd.append("--quiet")
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=None if progress else subprocess.PIPE, text=True)
    tail = "" if progress else "\n".join((proc.stderr or "").strip().splitlines()[-3:])
    return proc.returncode, time.perf_counter() - t0, tail


def scene_entry(path: Path, out: Path, seconds: float) -> dict:
    """The suite's entry of one scene from the benchmark's outputs in ``out``."""
    name = path.name
    thr = THRESHOLDS.get(name, Thresholds())
    report = json.loads((out / "report.json").read_text())
    methods = {}
    for method, e in (report["scenes"].get(name) or {}).items():
        frames_csv = out / f"frames_{name}_{method}.csv"
        if not frames_csv.exists():
            continue
        t_m, r_deg, _ = read_frames(frames_csv)
        methods[method] = {**score(t_m, r_deg, thr), "acc_5cm_5deg": e.get("acc_5cm_5deg"),
                           "build_s": e.get("build_s"), "query_ms_median": e.get("query_ms_median"),
                           "query_ms_p90": e.get("query_ms_p90"), "map_bytes": e.get("map_bytes")}
    return {"scene": name, "thresholds": asdict(thr), "seconds": seconds, "methods": methods,
            "training": training_summary(out / "models" / f"{name}.pt"), "benchmark_out": str(out),
            "notes": [n for n in report.get("notes", []) if n.startswith(name)]}


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}%"


def _len(t_m, thr: Thresholds) -> str:
    if t_m is None or not math.isfinite(t_m):
        return "inf"
    return f"{1000 * t_m:.1f} mm" if thr.right_t_m < 0.05 else f"{100 * t_m:.2f} cm"


def _num(v, digits: int = 1) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def markdown(entries: list[dict], skipped: dict[str, str], env: dict, commit: str | None, command: str) -> str:
    lines = [f"Real-data suite, commit {commit or '?'}, {env.get('cpu')} ({env.get('cpu_count')} cores, "
             f"bf16 {'yes' if env.get('cpu_fast_bf16') else 'no'}), `{command}`:", "",
             "| scene | thresholds | method | recall | localized | median error | build s | query ms median (p90) "
             "| map MB | wrong ok |", "|---|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        thr = Thresholds(**e["thresholds"])
        for method in METHODS:
            m = e["methods"].get(method)
            if m is None:
                continue
            mb = m.get("map_bytes")
            lines.append(f"| {e['scene']} | {thr.label()} | {method} | {_pct(m['recall'])} | "
                         f"{m['localized']}/{m['frames']} | {_len(m['median_t_m'], thr)} / {_num(m['median_r_deg'], 2)}° | "
                         f"{_num(m.get('build_s'))} | {_num(m.get('query_ms_median'))} ({_num(m.get('query_ms_p90'))}) | "
                         f"{'-' if mb is None else f'{mb / 1e6:.2f}'} | {m['wrong_ok']} |")
    lines += ["", "sceneloc_network = the same model's network alone (`--refine none`, its pose checked by the keyframes); "
              "wrong ok = ok but more than the scene's wrong-pose thresholds off (5 cm / 5° on TUM and the dinosaur, "
              "25 cm / 10° elsewhere)."]
    for e in entries:
        tr = e.get("training") or {}
        if tr:
            lines.append(f"- {e['scene']}: training {_num(tr.get('seconds'), 0)} s on {tr.get('frames')} views, "
                         f"{tr.get('excluded_views', 0)} left out by the view check; stop: {tr.get('stop') or '-'}")
    for name, why in skipped.items():
        lines.append(f"- {name}: skipped ({why})")
    return "\n".join(lines) + "\n"


def recall_plot(entries: list[dict]) -> np.ndarray:
    """Grouped bars: recall at each scene's thresholds, one bar per method."""
    w, h = 200 + 190 * max(1, len(entries)), 560
    img = np.full((h, w, 3), 255, np.uint8)
    ax = Axes(img, (95, 60, w - 25, h - 110), (0.0, float(len(entries))), (0.0, 135.0))  # room above 100% for the legend
    ax.frame("", "test views within the scene's thresholds (%)", "real-data suite: recall per scene",
             xticks=[], yticks=np.arange(0, 101, 20))
    bar = 0.8 / len(METHODS)
    for i, e in enumerate(entries):
        for j, method in enumerate(METHODS):
            m = e["methods"].get(method)
            if m is None:
                continue
            x0 = i + 0.1 + j * bar
            (u0, v0), (u1, v1) = ax.px(x0, 100 * m["recall"]), ax.px(x0 + bar * 0.9, 0.0)
            cv2.rectangle(img, (int(u0), int(v0)), (int(u1), int(v1)), METHOD_COLOURS[method], -1)
        label = f"{e['scene']} ({Thresholds(**e['thresholds']).label()})"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        u = int(ax.px(i + 0.5, 0)[0])
        cv2.putText(img, label, (u - tw // 2, ax.y1 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ax.legend([(m, METHOD_COLOURS[m], "dot") for m in METHODS], "tr")
    return img


def update_docs(doc: Path, table: str) -> None:
    """Replace the marked section of ``doc`` (docs/results.md) by ``table``."""
    common.replace_section(doc, SECTION_START, SECTION_END, table)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="folder of real scene folders (../shared/data)")
    p.add_argument("--out", type=Path, default=Path("runs/real_suite"))
    p.add_argument("--scenes", default=None, help="comma-separated scene folder names (default: all with ground truth)")
    p.add_argument("--benchmark-args", default="", help="more options for every `sceneloc benchmark` (default: none)")
    p.add_argument("--reuse", action="store_true", help="score an earlier run in OUT without running it again")
    p.add_argument("--docs", type=Path, default=None, help="replace the suite's section of this file (docs/results.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    common.add_results_argument(p)
    args = p.parse_args(argv)
    try:
        scenes, skipped = suite_scenes(args.data, [s for s in (args.scenes or "").split(",") if s] or None)
    except InputError as e:
        print(f"bench_real_suite: {e}", file=sys.stderr)
        return 2
    entries, failed = [], {}
    for path in scenes:
        out = args.out / path.name
        seconds = None
        if not args.reuse:
            rc, seconds, tail = run_scene(path, out, args.benchmark_args.split(), not args.quiet)
            if rc != 0:
                failed[path.name] = f"sceneloc benchmark exited {rc}: {tail}"
                continue
        entries.append(scene_entry(path, out, seconds))
    env = environment("cpu")
    commit = common.git_commit()
    command = "python " + " ".join(sys.argv)
    table = markdown(entries, {**skipped, **{k: f"failed: {v}" for k, v in failed.items()}}, env, commit, command)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "suite.md", table)
    if entries:
        write_png(args.out / "suite_recall.png", recall_plot(entries))
    path = common.write_results(common.results_path("bench_real_suite", args.results),
                                {"data": str(args.data), "scenes": entries, "skipped": skipped, "failed": failed},
                                env=env)
    if args.docs:
        update_docs(args.docs, table)
    print(table)
    print(f"results: {path}; table: {args.out / 'suite.md'}; plot: {args.out / 'suite_recall.png'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
