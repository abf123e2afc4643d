"""What the bench scripts share: scoring test frames, training-option variants, and writing result files.

Scores come from :mod:`sceneloc.benchmark.metrics` (the errors and accuracy buckets ``sceneloc benchmark``
reports). Results go to ``benchmarks/results/<YYYY-MM-DD>_<cpu-slug>/<script>.json`` with the environment
(:func:`sceneloc.runtime.environment`) and the git commit they were measured on (see benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import re
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sceneloc.benchmark.metrics import frame_errors, json_safe, summarize
from sceneloc.files import write_text_atomic
from sceneloc.localization.localizer import Localizer
from sceneloc.runtime import environment

BENCHMARKS = Path(__file__).resolve().parent
RESULTS = BENCHMARKS / "results"


def evenly_spaced(frames: Sequence, count: int) -> list:
    """At most ``count`` of ``frames``, evenly spaced from the first (how the scripts pick test frames)."""
    return list(frames[:: max(1, len(frames) // count)][:count])


def score_frames(cam_from_world_est: Sequence[np.ndarray | None], frames: Sequence, query_ms: Sequence[float] = (),
                 build_s: float | None = None, map_bytes: int | None = None) -> dict:
    """The metrics entry (``sceneloc.benchmark.metrics.METRIC_KEYS``) of poses estimated for ``frames``.

    ``frames`` are scene frames (anything with a ``cam_from_world``); an estimate of None is a failure. Without
    ``query_ms`` the query-time keys are infinite (null in JSON)."""
    t_m, r_deg = frame_errors(cam_from_world_est, [f.cam_from_world for f in frames])
    return summarize(t_m, r_deg, query_ms, build_s, map_bytes)


def evaluate(model_path: Path, scene, frames, device: str = "cpu", refine: str = "auto") -> dict:
    """Localize ``frames`` of ``scene`` with ``sceneloc.Localizer`` (its defaults; ``refine="none"``: the network
    alone) and score them: the metrics entry (map_bytes: the model file's size) plus the median network and
    RANSAC milliseconds."""
    loc = Localizer(model_path, device=device, refine=refine)
    results = [loc.localize(f.color_path, K=scene.K, name=f.name) for f in frames]
    out = score_frames([r.cam_from_world if r.ok else None for r in results], frames, [r.time_ms for r in results],
                       None, Path(model_path).stat().st_size)
    out["network_ms_median"] = float(np.median([r.time_ms_network for r in results]))
    out["ransac_ms_median"] = float(np.median([r.time_ms_ransac for r in results]))
    return out


def parse_variant(text: str, cls) -> dict:
    """``"head_batch=512,head_lr=0.002"`` -> ``{"head_batch": 512, "head_lr": 0.002}``.

    Keys are field names of the config dataclass ``cls`` (``head-batch`` works too); each value is parsed with
    the type of that field's flag (``sceneloc.cli.common.add_config_arguments``) and checked against its choices;
    ``none`` is None for fields whose default is None. ``""`` or ``"defaults"``: no change. Raises ValueError."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out: dict = {}
    if text.strip() in ("", "defaults"):
        return out
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key, value = key.strip().replace("-", "_"), value.strip()
        if not sep:
            raise ValueError(f"{item!r}: not KEY=VALUE")
        if key not in fields:
            raise ValueError(f"{key}: not a field of {cls.__name__} (one of {', '.join(fields)})")
        f = fields[key]
        if f.default is None and value.lower() in ("none", "null"):
            out[key] = None
            continue
        kind = f.metadata.get("type") or type(f.default)
        try:
            out[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
        except ValueError:
            raise ValueError(f"{key}={value}: not a {kind.__name__}") from None
        if f.metadata.get("choices") and out[key] not in f.metadata["choices"]:
            raise ValueError(f"{key}={value}: one of {', '.join(f.metadata['choices'])}")
    return out


def add_results_argument(p: argparse.ArgumentParser, flag: str = "--results") -> None:
    p.add_argument(flag, type=Path, default=None, metavar="JSON",
                   help="where the result goes (default: benchmarks/results/<date>_<cpu>/<script>.json)")


def cpu_slug(cpu: str) -> str:
    """``"Intel(R) Xeon(R) Processor @ 2.00GHz"`` -> ``"intel-xeon-processor"``; ``"AMD EPYC 7B13"`` ->
    ``"amd-epyc-7b13"``."""
    name = re.sub(r"\((r|tm)\)|@.*$|\bcpu\b", " ", cpu.lower())
    return re.sub(r"[^a-z0-9]+", "-", name).strip("-") or "unknown-cpu"


def results_path(script_name: str, out: str | Path | None = None) -> Path:
    """``out`` where given; else ``benchmarks/results/<YYYY-MM-DD>_<cpu-slug>/<script_name>.json``, or
    ``<script_name>_2.json``, ``_3``, ... where that exists already (a result is never overwritten by default)."""
    if out is not None:
        return Path(out)
    folder = RESULTS / f"{datetime.date.today().isoformat()}_{cpu_slug(environment('cpu')['cpu'])}"
    path, n = folder / f"{script_name}.json", 2
    while path.exists():
        path, n = folder / f"{script_name}_{n}.json", n + 1
    return path


def git_commit() -> str | None:
    """The short commit the checkout is at (None outside a git checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=BENCHMARKS, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def write_results(path: str | Path, payload: dict, device: str = "cpu", env: dict | None = None) -> Path:
    """Write ``payload`` as JSON to ``path`` (atomically; non-finite floats as null) after the script, its command
    line, the date, the git commit and ``env`` (default: ``sceneloc.runtime.environment(device)`` now)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"script": Path(sys.argv[0]).name, "command": shlex.join(["python", *sys.argv]),
              "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "commit": git_commit(),
              "environment": env if env is not None else environment(device), **payload}
    write_text_atomic(path, json.dumps(json_safe(record), indent=2) + "\n")
    return path


def replace_section(doc: Path, start: str, end: str, text: str) -> None:
    """Replace what lies between the markers ``start`` and ``end`` in ``doc`` (docs/results.md) by ``text``."""
    from sceneloc.errors import InputError
    from sceneloc.files import write_text_atomic

    body = Path(doc).read_text()
    if start not in body or end not in body:
        raise InputError(f"{doc}: no {start} ... {end} section to replace")
    head, rest = body.split(start, 1)
    _, tail = rest.split(end, 1)
    write_text_atomic(doc, f"{head}{start}\n{text}{end}{tail}")
