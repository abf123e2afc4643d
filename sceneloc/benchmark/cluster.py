"""Many scenes on Ray: each scene's build (and, for the benchmark, its queries) is one Ray task.

Ray does the scheduling, retries and transport: a task asks for ``num_cpus`` cores and trains with that many
threads; a worker that dies is retried by Ray (``max_retries``), and the retry resumes sceneloc's training from
the checkpoint the first attempt left beside its model (``MODEL.ckpt``, every ``checkpoint_minutes``); an
exception (bad input) is not retried (``retry_exceptions=False``) and marks that scene failed while the others
go on. What a task makes comes back to the driver as values (the benchmark's per-frame poses and times, the
model file's bytes), which the driver writes atomically into the usual folders, so the report has the form of
a serial run's.

Tasks read the scenes by path: on a cluster of several machines the data (and OUT, for the checkpoints) must be
at the same path on every node (a shared file system); where OUT is not writable on a node, a task works in a
temporary folder there (a retry on another node then trains from the start).
"""
from __future__ import annotations

import json
import os
import socket
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from sceneloc.benchmark.scene import SceneOptions, SceneOutcome, benchmark_scene
from sceneloc.errors import InputError
from sceneloc.files import write_bytes_atomic, write_text_atomic
from sceneloc.runtime import cpu_threads, environment
from sceneloc.scenes.detect import list_scenes
from sceneloc.training.trainer import checkpoint_path, train

MAX_RETRIES = 3  # attempts after a worker died (Ray's default for tasks, made explicit)
TASK_FILE = "task.json"  # in a scene's work folder: which process on which node runs (ran) it, and the attempt


def _ray():
    try:
        import ray  # optional: pip install "sceneloc[cluster]"
    except ImportError:
        raise InputError("--cluster needs Ray: pip install 'sceneloc[cluster]' (or pip install ray)") from None
    return ray


def connect(cluster: str) -> dict:
    """Join a Ray cluster: ``local`` starts one on this machine, ``auto`` joins the running one (``ray start``,
    RAY_ADDRESS) or else starts a local one, anything else is a cluster address (``HOST:PORT`` or
    ``ray://HOST:PORT``). Already connected (``ray.init`` called by the caller): that cluster is used.
    Returns ``{"address", "cpus", "nodes"}``."""
    ray = _ray()
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            if cluster == "local":
                ray.init(**kw)
            elif cluster == "auto":
                try:
                    ray.init(address="auto", **kw)
                except ConnectionError:
                    ray.init(**kw)
            else:
                ray.init(address=cluster, **kw)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise InputError(f"--cluster {cluster}: cannot connect to a Ray cluster ({str(e).splitlines()[0]})") \
                from None
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return {"address": ray.get_runtime_context().gcs_address, "cpus": int(ray.cluster_resources().get("CPU", 0)),
            "nodes": len(nodes), "node_cpus": [int(n["Resources"].get("CPU", 0)) for n in nodes]}


def cores_per_task(info: dict, n_scenes: int, requested: int | None) -> int:
    """Cores a scene's task asks for: ``requested``, else the cluster's cores shared out over the scenes; never
    more than the largest node has (a task runs on one node)."""
    biggest = max(info["node_cpus"] or [1])
    if requested is not None:
        if requested < 1:
            raise InputError(f"--cores-per-scene {requested}: must be at least 1")
        if requested > biggest:
            raise InputError(f"--cores-per-scene {requested}: the largest node of the cluster has {biggest} cores")
        return requested
    return max(1, min(biggest, info["cpus"] // max(1, n_scenes)))


def _work_folder(preferred: Path) -> Path:
    try:
        preferred.mkdir(parents=True, exist_ok=True)
        return preferred
    except OSError:  # OUT is not on this node: a private folder here (no resume across nodes)
        return Path(tempfile.mkdtemp(prefix="sceneloc-task-"))


def _note_task(work: Path) -> int:
    """Record this attempt (pid, node) in the work folder; returns the attempt number (1 = first)."""
    path = work / TASK_FILE
    try:
        attempt = json.loads(path.read_text()).get("attempt", 0) + 1
    except (OSError, ValueError):
        attempt = 1
    write_text_atomic(path, json.dumps({"pid": os.getpid(), "node": socket.gethostname(), "attempt": attempt,
                                        "started": time.time()}) + "\n")
    return attempt


# --- the tasks (plain functions; ray.remote wraps them at submission) --------------------------------

def _benchmark_task(scene_root: str, work: str, options: SceneOptions) -> tuple[SceneOutcome, bytes | None]:
    """One scene of the benchmark on a worker: its outcome and the trained model's bytes (None: none trained)."""
    folder = _work_folder(Path(work))
    attempt = _note_task(folder)
    model_path = folder / "model" / f"{Path(scene_root).name}.pt"
    opts = SceneOptions(**{**options.__dict__, "resume": True, "progress": False, "parallel": False})
    outcome = benchmark_scene(Path(scene_root), folder, model_path, opts)
    if attempt > 1:
        outcome.notes.append(f"{outcome.name}: attempt {attempt} (a worker died during an earlier one)")
    return outcome, model_path.read_bytes() if model_path.exists() else None


@dataclass
class TrainOutcome:
    name: str
    model: bytes
    summary: dict


def _train_task(scene_root: str, work: str, minutes, iterations, device: str, threads: int,
                train_options: dict) -> TrainOutcome:
    folder = _work_folder(Path(work))
    attempt = _note_task(folder)
    name = Path(scene_root).name
    model_path = folder / f"{name}.pt"
    resumed = checkpoint_path(model_path).exists()
    r = train(scene_root, model_path, minutes=minutes, iterations=iterations, device=device, progress=False,
              threads=threads, resume=resumed, **train_options)
    summary = {"status": "ok", "seconds": round(r.seconds, 1), "iterations": r.iterations, "bytes": r.bytes,
               "supervision": r.supervision, "attempts": attempt, "resumed": resumed, "node": socket.gethostname(),
               "threads": threads}
    return TrainOutcome(name, model_path.read_bytes(), summary)


# --- the driver ------------------------------------------------------------------------------------

def _failure(e: BaseException, ray) -> str:
    """The reason a task failed, in one line: the InputError's own message for bad input."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, InputError):
        return str(cause)
    if isinstance(e, ray.exceptions.RayTaskError) and cause is not None:
        return f"internal error: {type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}"
    if isinstance(e, ray.exceptions.WorkerCrashedError):
        return f"the worker died on every attempt ({1 + MAX_RETRIES})"
    return f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"


def _gather(ray, refs: dict, desc: str, progress: bool) -> dict:
    """``{name: value or BaseException}`` as tasks finish (with a progress bar and ETA over the scenes)."""
    results: dict = {}
    pending = {ref: name for name, ref in refs.items()}
    bar = tqdm(total=len(refs), desc=desc, unit="scene", disable=not progress)
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            name = pending.pop(ref)
            try:
                results[name] = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - reported per scene; the other scenes go on
                results[name] = e
            bar.update()
    bar.close()
    return results


def run_scenes(scene_paths: list[Path], work: Path, options: SceneOptions, cluster: str,
               cores_per_scene: int | None, progress: bool) -> tuple[dict, dict, dict]:
    """The benchmark's scenes as Ray tasks: ``{scene: (outcome, model bytes)}``, ``{scene: failure reason}`` and
    the cluster's description."""
    ray = _ray()
    info = connect(cluster)
    cores = cores_per_task(info, len(scene_paths), cores_per_scene)
    task = ray.remote(_benchmark_task).options(num_cpus=cores, max_retries=MAX_RETRIES, retry_exceptions=False)
    opts = SceneOptions(**{**options.__dict__, "threads": cores})
    refs = {p.name: task.remote(str(p.resolve()), str((work / p.name).resolve()), opts) for p in scene_paths}
    results = _gather(ray, refs, "benchmark: scenes", progress)
    done = {k: v for k, v in results.items() if not isinstance(v, BaseException)}
    failed = {k: _failure(v, ray) for k, v in results.items() if isinstance(v, BaseException)}
    info["cores_per_scene"] = cores
    return done, failed, info


def train_all(data: str | Path, out_dir: str | Path, cluster: str | None = None, scenes: list[str] | None = None,
              minutes: float | str | None = "auto", iterations: int | None = None, device: str = "auto",
              cores_per_scene: int | None = None, progress: bool = True, **train_options) -> dict:
    """Train a model for every scene of a dataset into ``out_dir/<scene>.pt`` (a folder ``sceneloc localize``
    picks scenes from); on Ray with ``cluster`` (``auto``, ``local`` or an address), else one scene after the
    other. A scene that fails (bad input) is reported with its reason; the others are trained. Writes and returns
    the summary ``out_dir/train_all.json``."""
    out_dir = Path(out_dir)
    paths = list_scenes(data)
    if scenes:
        by_name = {p.name: p for p in paths}
        missing = [n for n in scenes if n not in by_name]
        if missing:
            raise InputError(f"{data}: no scene named {', '.join(missing)} (available: {', '.join(by_name)})")
        paths = [by_name[n] for n in scenes]
    if minutes is None and iterations is None:
        raise InputError("train-all: give --minutes or --iterations")
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / ".work"
    t0 = time.perf_counter()
    summary: dict = {"data": str(data), "cluster": None, "minutes": minutes, "iterations": iterations,
                     "scenes": {}, "environment": environment(device)}
    if cluster is None:
        for p in tqdm(paths, desc="train-all", unit="scene", disable=not progress):
            try:
                resumed = checkpoint_path(out_dir / f"{p.name}.pt").exists()
                r = train(p, out_dir / f"{p.name}.pt", minutes=minutes, iterations=iterations, device=device,
                          progress=progress, resume=resumed, **train_options)
                summary["scenes"][p.name] = {"status": "ok", "seconds": round(r.seconds, 1), "iterations": r.iterations,
                                             "bytes": r.bytes, "supervision": r.supervision, "resumed": resumed}
            except InputError as e:
                summary["scenes"][p.name] = {"status": "failed", "reason": str(e)}
    else:
        ray = _ray()
        info = connect(cluster)
        cores = cores_per_task(info, len(paths), cores_per_scene)
        task = ray.remote(_train_task).options(num_cpus=cores, max_retries=MAX_RETRIES, retry_exceptions=False)
        refs = {p.name: task.remote(str(p.resolve()), str((work / p.name).resolve()), minutes, iterations, device,
                                    cores, train_options) for p in paths}
        results = _gather(ray, refs, "train-all: scenes", progress)
        for p in paths:
            value = results[p.name]
            if isinstance(value, BaseException):
                summary["scenes"][p.name] = {"status": "failed", "reason": _failure(value, ray)}
                continue
            write_bytes_atomic(out_dir / f"{p.name}.pt", value.model)
            summary["scenes"][p.name] = value.summary
        summary["cluster"] = {**info, "cores_per_scene": cores}
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    summary["environment"]["cpu_count_driver"] = cpu_threads()
    write_text_atomic(out_dir / "train_all.json", json.dumps(summary, indent=2) + "\n")
    return summary
