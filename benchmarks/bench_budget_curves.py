"""Accuracy against build time on the real suite: sceneloc (with its keyframes) and its network alone, per budget.

    python benchmarks/bench_budget_curves.py ../shared/data --scenes tum_fr1_rpy,dino_ring --minutes 1.5 3 6

Each scene is trained once per fixed budget (``sceneloc benchmark SCENE --minutes M --methods sceneloc``, its own
process, as the suite runs it: bench_real_suite.run_scene) and scored at the scene's thresholds
(bench_real_suite.THRESHOLDS). Writes the result JSON (benchmarks/README.md), ``OUT/curves.md`` and
``OUT/curves.png`` (recall against build seconds, one panel per scene). SIFT is not rebuilt: its figures are the
suite's (docs/results.md), since its build does not depend on the budget.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from sceneloc.benchmark.plots import Axes, write_png
from sceneloc.benchmark.report import METHOD_COLOURS
from sceneloc.errors import InputError
from sceneloc.files import write_text_atomic
from sceneloc.runtime import environment

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, however the script is started
import bench_real_suite as suite  # noqa: E402
import common  # noqa: E402

METHODS = ("sceneloc", "sceneloc_network")


def curves_plot(points: dict) -> np.ndarray:
    """Recall (%) against build seconds (log axis), a panel per scene side by side, a line per method."""
    scenes = list(points)
    pw, h = 520, 460
    img = np.full((h, pw * len(scenes), 3), 255, np.uint8)
    for k, scene in enumerate(scenes):
        xs = [p["build_s"] for m in METHODS for p in points[scene].get(m, []) if p["build_s"]]
        lo, hi = (math.log10(min(xs) * 0.8), math.log10(max(xs) * 1.25)) if xs else (1.0, 3.0)
        ax = Axes(img, (k * pw + 95, 60, k * pw + pw - 25, h - 80), (lo, hi), (0.0, 105.0))
        ticks = [math.log10(t) for t in (30, 60, 100, 200, 300, 600, 1000) if lo <= math.log10(t) <= hi]
        ax.frame("build s", "test views right (%)", f"{scene}", xticks=ticks, yticks=np.arange(0, 101, 20),
                 xfmt=lambda t: f"{10 ** t:.0f}")
        for m in METHODS:
            pts = sorted((p["build_s"], 100 * p["recall"]) for p in points[scene].get(m, []) if p["build_s"])
            if pts:
                x, y = np.log10([q[0] for q in pts]), np.array([q[1] for q in pts])
                ax.polyline(x, y, METHOD_COLOURS[m])
                ax.dots(x, y, METHOD_COLOURS[m], 4)
        ax.legend([(m, METHOD_COLOURS[m], "line") for m in METHODS], "br")
    return img


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="folder of real scene folders (../shared/data)")
    p.add_argument("--scenes", default=None, help="comma-separated scene folder names (default: all with ground truth)")
    p.add_argument("--minutes", type=float, nargs="+", default=[1.5, 3.0, 6.0], help="training budgets")
    p.add_argument("--out", type=Path, default=Path("runs/budget_curves"))
    p.add_argument("--reuse", action="store_true", help="score earlier runs in OUT without running them again")
    common.add_results_argument(p)
    args = p.parse_args(argv)
    try:
        scenes, _ = suite.suite_scenes(args.data, [s for s in (args.scenes or "").split(",") if s] or None)
    except InputError as e:
        print(f"bench_budget_curves: {e}", file=sys.stderr)
        return 2
    entries, points, failed = [], {}, {}
    for path in scenes:
        for minutes in args.minutes:
            out = args.out / f"{path.name}_{minutes:g}min"
            seconds = None
            if not args.reuse:
                rc, seconds, tail = suite.run_scene(path, out, ["--minutes", f"{minutes:g}", "--methods", "sceneloc"],
                                                    False)
                if rc != 0:
                    failed[f"{path.name} {minutes:g}"] = f"sceneloc benchmark exited {rc}: {tail}"
                    continue
            e = suite.scene_entry(path, out, seconds)
            e["minutes"] = minutes
            entries.append(e)
            for m in METHODS:
                if m in e["methods"]:
                    points.setdefault(path.name, {}).setdefault(m, []).append(
                        {"minutes": minutes, **{k: e["methods"][m][k] for k in ("recall", "build_s", "median_t_m",
                                                                                "median_r_deg", "wrong_ok")}})
    env = environment("cpu")
    lines = [f"Budget curves, commit {common.git_commit() or '?'}, {env.get('cpu')} ({env.get('cpu_count')} cores, "
             f"bf16 {'yes' if env.get('cpu_fast_bf16') else 'no'}), `python {' '.join(sys.argv)}`:", "",
             "| scene | thresholds | minutes | build s | sceneloc | network alone | median (sceneloc / network) | "
             "wrong ok | keyframes |", "|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        thr = suite.Thresholds(**e["thresholds"])
        s, n = e["methods"].get("sceneloc", {}), e["methods"].get("sceneloc_network", {})
        refine = "refine" if "refined with" in " ".join(e["notes"]) else "check"
        lines.append(f"| {e['scene']} | {thr.label()} | {e['minutes']:g} | {suite._num(s.get('build_s'))} | "
                     f"{suite._pct(s.get('recall'))} | {suite._pct(n.get('recall'))} | "
                     f"{suite._len(s.get('median_t_m'), thr)} / {suite._len(n.get('median_t_m'), thr)} | "
                     f"{s.get('wrong_ok', '-')} / {n.get('wrong_ok', '-')} | {refine} |")
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "curves.md", table)
    if points:
        write_png(args.out / "curves.png", curves_plot(points))
    path = common.write_results(common.results_path("bench_budget_curves", args.results),
                                {"data": str(args.data), "runs": entries, "points": points, "failed": failed}, env=env)
    print(table)
    print(f"results: {path}; table: {args.out / 'curves.md'}; plot: {args.out / 'curves.png'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
