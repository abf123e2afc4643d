"""How sceneloc and the SIFT baseline grow with the training set: synthetic scenes of 600 to 7,000 frames.

Two ways a scene grows (``--kinds``):

- ``dense``: more laps of the default room (2 to 23 training laps of 300 frames), the same test lap: as many
  different views as a real scene of that size, in the same space; accuracy should hold and cost stay flat;
- ``wide``: a building of that many default-sized rooms side by side (``sceneloc.scenes.building``, 600 training
  frames a room), test laps sampled so that every size has about 300 test frames: coverage grows with size.

Each scene runs ``python -m sceneloc benchmark SCENE`` twice, as its own process each time: sceneloc with its
network alone (training and queries) and the SIFT baseline (map and queries), so the peak memory (RSS, from
``wait4``) of each is its own. Per size the result JSON holds build time by stage, peak RSS, map bytes, query
median and p90, and recall at 5 cm / 5° of sceneloc, the network alone and SIFT; ``OUT/scale_<kind>.png`` plots
them against frames (log axes), ``--docs`` rewrites the marked section of docs/results.md.

    python benchmarks/bench_scale.py --out runs/scale --docs docs/results.md

Scenes are stored at 320x240 by default, rendered at twice that and area-averaged, as a 7-Scenes frame resized to
sceneloc's training size is (sceneloc trains at that size either way; SIFT maps 640x480 frames 4x slower, which at
7,000 frames is most of an hour on 2 cores): ``--width 640 --height 480`` for 7-Scenes' size.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sceneloc.benchmark.plots import Axes, write_png
from sceneloc.benchmark.report import METHOD_COLOURS
from sceneloc.files import write_text_atomic
from sceneloc.network.model_file import read_model_payload
from sceneloc.runtime import environment
from sceneloc.scenes.building import synth_building
from sceneloc.scenes.synthetic import synth_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

METHODS = ("sceneloc", "sceneloc_network", "sift")
FRAMES_PER_LAP = 300
TEST_FRAMES = 300  # about this many test frames at every size
# rendered at twice the size and area-averaged: a 320x240 render of single ray samples aliases the textures, and
# the network alone then localized 16% of the default room's test lap within 5 cm / 5° (keyframes: 94%)
SUPERSAMPLE = 2
SECTION_START, SECTION_END = "<!-- scale:start -->", "<!-- scale:end -->"


def scene_for(kind: str, frames: int, root: Path, width: int, height: int) -> tuple[Path, int]:
    """(the scene folder, its training frames): rendered once, reused while its synth.json matches."""
    if kind == "dense":
        laps = max(2, round(frames / FRAMES_PER_LAP))
        # the default room's laps 0 and 1 train and lap 2 tests; more laps come after them
        seeds = [0, 1] + list(range(3, laps + 1)) + [2]
        folder = root / f"dense_{laps * FRAMES_PER_LAP}"
        want = {"train_sequences": laps, "trajectory_seeds": seeds, "width": width, "height": height,
                "supersample": SUPERSAMPLE}
        if not _matches(folder, want):
            synth_scene(folder, frames=FRAMES_PER_LAP, train_seqs=laps, test_seqs=1, width=width, height=height,
                        trajectory_seeds=seeds, test_frames=TEST_FRAMES, overwrite=True, progress=False,
                        supersample=SUPERSAMPLE)
        return folder, laps * FRAMES_PER_LAP
    rooms = max(1, round(frames / (2 * FRAMES_PER_LAP)))
    folder = root / f"wide_{rooms * 2 * FRAMES_PER_LAP}"
    test_frames = max(25, TEST_FRAMES // rooms)
    want = {"rooms": rooms, "test_frames": test_frames, "width": width, "height": height, "supersample": SUPERSAMPLE}
    if not _matches(folder, want):
        synth_building(folder, rooms=rooms, frames=FRAMES_PER_LAP, test_frames=test_frames, width=width,
                       height=height, overwrite=True, progress=False, supersample=SUPERSAMPLE)
    return folder, rooms * 2 * FRAMES_PER_LAP


def _matches(folder: Path, want: dict) -> bool:
    try:
        meta = json.loads((folder / "synth.json").read_text())
    except (OSError, ValueError):
        return False
    return all(meta.get(k) == v for k, v in want.items())


def run_measured(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """(exit code, seconds, peak RSS in GB of the process and the children it waited for)."""
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, time.perf_counter() - t0, usage.ru_maxrss * 1024 / 2**30  # Linux: kilobytes


def measure(scene: Path, name: str, out: Path, reuse: frozenset[str] = frozenset(), sift: bool = True) -> dict:
    """Both runs on one scene: the metrics per method, and the build's stages, peak RSS and map bytes. A group in
    ``reuse`` whose report is there from an earlier run (of the same scene) is read, not run again; ``sift``
    False leaves the baseline out."""
    entry: dict = {"methods": {}, "reused": []}
    groups = (("sceneloc", "sceneloc"), ("sift", "sift")) if sift else (("sceneloc", "sceneloc"),)
    for group, methods in groups:  # sceneloc brings its network alone
        run_out = out / name / group
        measured_file = out / name / f"{group}_process.json"
        if group in reuse and (run_out / "report.json").is_file() and measured_file.is_file():
            seconds, peak_gb = json.loads(measured_file.read_text())
            entry["reused"].append(group)
        else:
            cmd = [sys.executable, "-m", "sceneloc", "benchmark", str(scene), "--methods", methods, "--out",
                   str(run_out), "--quiet"]
            print(f"bench_scale: {name}: {shlex.join(cmd)}", flush=True)
            rc, seconds, peak_gb = run_measured(cmd, out / f"{name}_{group}.log")
            if rc != 0:
                raise SystemExit(f"bench_scale: {name} {group} failed (exit {rc}); see {out / f'{name}_{group}.log'}")
            write_text_atomic(measured_file, json.dumps([seconds, peak_gb]))
        report = json.loads((run_out / "report.json").read_text())
        for method, metrics in next(iter(report["scenes"].values())).items():
            entry["methods"][method] = dict(metrics, peak_rss_gb=round(peak_gb, 3), process_s=round(seconds, 1))
        if group == "sceneloc":
            meta = read_model_payload(next((run_out / "models").glob("*.pt")))["meta"]
            tr = meta["training"]
            entry["sceneloc_build"] = {"timings_s": tr.get("timings_s"), "views": tr.get("views"),
                                       "keyframes": {k: (meta.get("keyframes") or {}).get(k)
                                                     for k in ("count", "bytes", "cover_share")},
                                       "stop": (tr.get("auto") or {}).get("stop"),
                                       "cycle_minutes": (tr.get("auto") or {}).get("cycle_minutes")}
        else:
            map_json = next((run_out / "work").rglob("map.json"), None)
            if map_json is not None:
                entry["sift_build"] = {"timings_s": {k: round(v, 1) for k, v in
                                                     json.loads(map_json.read_text())["timings_s"].items()
                                                     if not k.endswith("_cpu")}}
    return entry


def _fmt(v, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def _cm(t_m) -> str:
    return "-" if t_m is None or not math.isfinite(t_m) else f"{100 * t_m:.2f} cm"


def table(entries: list[dict], header: str) -> str:
    lines = [header, "", "| kind | frames | method | 5cm/5° | median error | build s | peak RSS GB | query ms median "
             "(p90) | map MB |", "|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        for method in METHODS:
            m = e["methods"].get(method)
            if m is None:
                continue
            lines.append(f"| {e['kind']} | {e['frames']} | {method} | {100 * m['acc_5cm_5deg']:.1f}% | "
                         f"{_cm(m['median_t_m'])} / {_fmt(m['median_r_deg'], 2)}° | "
                         f"{_fmt(m.get('build_s'))} | {_fmt(m['peak_rss_gb'], 2)} | "
                         f"{_fmt(m['query_ms_median'])} ({_fmt(m['query_ms_p90'])}) | {m['map_bytes'] / 1e6:.1f} |")
    lines.append("")
    for e in entries:
        b = e.get("sceneloc_build") or {}
        views, kf, t = b.get("views") or {}, b.get("keyframes") or {}, b.get("timings_s") or {}
        sift_t = (e.get("sift_build") or {}).get("timings_s") or {}
        lines.append(f"- {e['kind']} {e['frames']}: sceneloc trained on {views.get('loaded')} of "
                     f"{views.get('in_source')} views (budget {views.get('memory_budget_gb')} GB), "
                     f"{kf.get('count')} keyframes ({_fmt((kf.get('bytes') or 0) / 1e6)} MB); stages s: "
                     + ", ".join(f"{k} {v}" for k, v in t.items()) + "; SIFT stages s: "
                     + ", ".join(f"{k} {v}" for k, v in sift_t.items()))
    return "\n".join(lines) + "\n"


def plot(entries: list[dict], kind: str) -> np.ndarray:
    """Four panels against training frames (log axes): build s, peak RSS GB, query ms, recall at 5 cm / 5°."""
    rows = [e for e in entries if e["kind"] == kind]
    panels = [("build s", "build_s", True), ("peak RSS GB", "peak_rss_gb", True),
              ("query ms (median)", "query_ms_median", True), ("5cm/5deg %", "acc_5cm_5deg", False)]
    w, h = 1240, 420
    img = np.full((h, w, 3), 255, np.uint8)
    frames = np.array([e["frames"] for e in rows], float)
    xlim = (math.log10(frames.min()) - 0.1, math.log10(frames.max()) + 0.1)
    xticks = [math.log10(v) for v in (500, 1000, 2000, 5000, 10000) if xlim[0] <= math.log10(v) <= xlim[1]]
    for p, (label, key, log) in enumerate(panels):
        vals = {m: np.array([e["methods"].get(m, {}).get(key, np.nan) for e in rows], float) for m in METHODS}
        if key == "acc_5cm_5deg":
            vals = {m: 100 * v for m, v in vals.items()}
        allv = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in vals.values()] or [np.ones(1)])
        if log:
            vals = {m: np.log10(np.maximum(v, 1e-3)) for m, v in vals.items()}
            lo, hi = math.log10(allv.min()) - 0.15, math.log10(allv.max()) + 0.15
            ylim = (lo, max(hi, lo + 0.5))
            yticks = [math.log10(m * 10.0 ** k) for k in range(math.floor(lo), math.ceil(ylim[1]) + 1)
                      for m in (1, 2, 5) if ylim[0] <= math.log10(m * 10.0 ** k) <= ylim[1]]
        else:
            ylim, yticks = (0.0, 105.0), np.arange(0, 101, 20)
        x0 = 70 + p * 300
        ax = Axes(img, (x0, 50, x0 + 220, h - 80), xlim, ylim)
        ax.frame("frames (log)", "", f"{kind}: {label}", xticks=xticks, yticks=yticks,
                 xfmt=lambda t: f"{10 ** t:.0f}", yfmt=(lambda t: f"{10 ** t:g}") if log else None)
        for m in METHODS:
            ok = np.isfinite(vals[m])
            if ok.any():
                ax.polyline(np.log10(frames[ok]), vals[m][ok], METHOD_COLOURS[m])
                ax.dots(np.log10(frames[ok]), vals[m][ok], METHOD_COLOURS[m], radius=4)
        if p == len(panels) - 1:
            ax.legend([(m, METHOD_COLOURS[m], "dot") for m in METHODS], "bl")
    return img


def update_docs(doc: Path, text: str) -> None:
    common.replace_section(doc, SECTION_START, SECTION_END, text)


def report_only(args) -> int:
    """Table, plots and docs from result files: their entries, and the one-room scene in the wide series too."""
    docs = [json.loads(Path(p).read_text()) for p in args.report]
    entries = [e for d in docs for e in d["entries"]]
    room = next((e for e in entries if e["frames"] == 2 * FRAMES_PER_LAP), None)
    if room is not None and any(e["kind"] == "wide" for e in entries) and \
            not any(e["kind"] == "wide" and e["frames"] == room["frames"] for e in entries):
        entries.append(dict(room, kind="wide"))  # one room of the building is the default room
    entries.sort(key=lambda e: (e["kind"], e["frames"]))
    env, first = docs[0]["environment"], docs[0]
    header = (f"Scaling benchmark, commits {', '.join(sorted({d['commit'] or '?' for d in docs}))}, {env['cpu']} "
              f"({env['cpu_count']} cores, bf16 {'yes' if env['cpu_fast_bf16'] else 'no'}), scenes "
              f"{first['width']}x{first['height']}; " + "; ".join(f"`{d['command']}`" for d in docs) + ":")
    write_text_atomic(args.out / "scale.md", table(entries, header))
    for kind in sorted({e["kind"] for e in entries}):
        write_png(args.out / f"scale_{kind}.png", plot(entries, kind))
    if args.docs:
        update_docs(args.docs, (args.out / "scale.md").read_text())
    print((args.out / "scale.md").read_text())
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/scale"))
    p.add_argument("--scenes-dir", type=Path, default=None, help="where the rendered scenes go (default: OUT/scenes)")
    p.add_argument("--kinds", default="dense,wide")
    p.add_argument("--sizes", default="600,2100,6900", help="training frames per scene (rounded to whole laps/rooms)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--docs", type=Path, default=None, help="rewrite the marked section of this file (docs/results.md)")
    p.add_argument("--sift-max-frames", type=int, default=None,
                   help="leave the SIFT baseline out of scenes with more training frames (its map is the longest "
                        "part: about 0.2 s a frame on 2 cores)")
    p.add_argument("--reuse", default="", help="comma-separated groups (sceneloc, sift) whose earlier reports in "
                   "OUT are read instead of run again (after a change that touches only the other)")
    p.add_argument("--report", type=Path, nargs="+", default=None, metavar="JSON",
                   help="measure nothing: the table, plots and docs section of these results together (runs of "
                        "other kinds or sizes; the smallest dense scene stands for one room of the wide series)")
    common.add_results_argument(p)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report:
        return report_only(args)
    scenes_dir = args.scenes_dir or args.out / "scenes"
    entries, measured, path = [], {}, common.results_path("bench_scale", args.results)
    for kind in args.kinds.split(","):
        for size in (int(s) for s in args.sizes.split(",")):
            folder, frames = scene_for(kind, size, scenes_dir, args.width, args.height)
            # one room is the default room with its two laps: dense and wide share their smallest scene
            key = "room" if frames == 2 * FRAMES_PER_LAP else folder.name
            if key not in measured:
                sift = args.sift_max_frames is None or frames <= args.sift_max_frames
                measured[key] = measure(folder, folder.name, args.out, frozenset(filter(None, args.reuse.split(","))),
                                        sift)
            entries.append({"kind": kind, "frames": frames, "scene": folder.name, **measured[key]})
            # written after every size: a run stopped later keeps what it measured
            env = environment("cpu")
            header = (f"Scaling benchmark, commit {common.git_commit()}, {env['cpu']} ({env['cpu_count']} cores, "
                      f"bf16 {'yes' if env['cpu_fast_bf16'] else 'no'}), scenes {args.width}x{args.height}, "
                      f"`{shlex.join(['python', *sys.argv])}`:")
            write_text_atomic(args.out / "scale.md", table(entries, header))
            common.write_results(path, {"width": args.width, "height": args.height, "entries": entries})
    for kind in {e["kind"] for e in entries}:
        write_png(args.out / f"scale_{kind}.png", plot(entries, kind))
    if args.docs:
        update_docs(args.docs, (args.out / "scale.md").read_text())
    print((args.out / "scale.md").read_text())
    print(f"bench_scale: wrote {path} and {args.out}/scale_*.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
