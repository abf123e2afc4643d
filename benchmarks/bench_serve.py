"""Load benchmark of ``sceneloc serve``: N concurrent clients over loopback against the in-process localizer.

    python benchmarks/bench_serve.py --scene SCENE --model MODEL [--clients 1 4 16] [--seconds 120]
                                     [--workers 0] [--frames 60] [--inprocess-seconds 30]

First, in this process, the localizer on the scene's test frames (the same PNG bytes the clients send, decoded
as the service decodes them): the query time of one query at a time (with the threads a service worker gets, and
with torch's default threads as ``sceneloc localize`` runs), and the throughput of ``workers`` threads at once
(what the cores allow in-process). Then ``sceneloc serve MODEL`` in a subprocess (its defaults, or ``--workers``),
and for each N, N client threads (one httpx connection each) send the frames round-robin for ``--seconds``:
throughput (answers a second), latency p50/p90/p99, errors (anything but 200; 503s counted apart), the served
poses' 5cm/5deg recall against ground truth, and the server's resident memory at the start and end of each phase
(/proc). Targets on 2 cores (issue 24): p50 within 15 ms of the in-process query time at one client, throughput
at 4 clients at least 90% of in-process, no errors below the queue limit, flat memory.
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import torch

from sceneloc.geometry import make_rigid, matrix_from_quat_wxyz
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.uploads import decode_image
from sceneloc.runtime import cpu_threads
from sceneloc.scenes.sevenscenes import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def _pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def in_process(model: Path, frames, bodies: list[bytes], K, workers: int, threads: int, seconds: float) -> dict:
    """The localizer without HTTP: one query at a time (``threads`` and torch's default threads), then ``workers``
    threads at once for ``seconds`` (queries a second)."""
    default_threads = torch.get_num_threads()
    loc = Localizer(model, device="cpu")
    out = {}
    for label, n in (("worker_threads", threads), ("default_threads", default_threads)):
        torch.set_num_threads(n)
        for b in bodies[:3]:  # warm-up
            loc.localize(decode_image(b), K=K)
        times = []
        for b in bodies:
            t0 = time.perf_counter()
            loc.localize(decode_image(b), K=K)
            times.append(1000 * (time.perf_counter() - t0))
        out[f"query_ms_{label}"] = {"threads": n, "p50": _pct(times, 50), "p90": _pct(times, 90), "n": len(times)}
    torch.set_num_threads(threads)
    done = [0] * workers
    stop = time.perf_counter() + seconds

    def work(w: int) -> None:
        i = w
        while time.perf_counter() < stop:
            loc.localize(decode_image(bodies[i % len(bodies)]), K=K)
            done[w] += 1
            i += workers

    t0 = time.perf_counter()
    pool = [threading.Thread(target=work, args=(w,)) for w in range(workers)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    out["throughput_qps"] = round(sum(done) / (time.perf_counter() - t0), 2)
    out["workers"], out["threads_per_worker"] = workers, threads
    torch.set_num_threads(default_threads)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(model: Path, workers: int, log: Path, extra: list[str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    cmd = [sys.executable, "-m", "sceneloc", "serve", str(model), "--port", str(port), *extra]
    if workers:
        cmd += ["--workers", str(workers)]
    proc = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"bench_serve: the server exited ({proc.returncode}): {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("bench_serve: the server did not start within 120 s")


def load_phase(url: str, scene_name: str, bodies: list[bytes], frames, clients: int, seconds: float, pid: int) -> dict:
    """``clients`` threads, one connection each, sending frames round-robin for ``seconds``."""
    lat: list[list[float]] = [[] for _ in range(clients)]
    codes: list[dict] = [{} for _ in range(clients)]
    poses: list[list] = [[] for _ in range(clients)]
    rss = [rss_bytes(pid)]
    stop_at = time.perf_counter() + seconds
    sampling = threading.Event()

    def sample() -> None:
        while not sampling.wait(1.0):
            rss.append(rss_bytes(pid))

    def client(c: int) -> None:
        i = c * max(1, len(bodies) // clients)
        with httpx.Client(base_url=url, timeout=60, headers={"Content-Type": "image/png"}) as http:
            while time.perf_counter() < stop_at:
                k = i % len(bodies)
                t0 = time.perf_counter()
                try:
                    r = http.post(f"/v1/scenes/{scene_name}/localize", content=bodies[k])
                    code = r.status_code
                except httpx.HTTPError as e:
                    code = type(e).__name__
                    r = None
                lat[c].append(1000 * (time.perf_counter() - t0))
                codes[c][code] = codes[c].get(code, 0) + 1
                if r is not None and code == 200:
                    rec = r.json()["results"][0]
                    poses[c].append((k, rec["cam_from_world"]))
                i += 1

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.perf_counter()
    pool = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    wall = time.perf_counter() - t0
    sampling.set()
    rss.append(rss_bytes(pid))
    all_codes: dict = {}
    for d in codes:
        for k, v in d.items():
            all_codes[str(k)] = all_codes.get(str(k), 0) + v
    ok_lat = [x for c in range(clients) for x in lat[c]]
    est, gt = [], []
    for c in range(clients):
        for k, cfw in poses[c]:
            est.append(None if cfw is None else make_rigid(matrix_from_quat_wxyz(np.array(cfw["quat_wxyz"])),
                                                           np.array(cfw["t"])))
            gt.append(frames[k])
    acc = common.score_frames(est, gt)["acc_5cm_5deg"] if est else None
    answered = all_codes.get("200", 0)
    return {"clients": clients, "seconds": round(wall, 1), "answers": answered,
            "throughput_qps": round(answered / wall, 2),
            "latency_ms": {"p50": _pct(ok_lat, 50), "p90": _pct(ok_lat, 90), "p99": _pct(ok_lat, 99)},
            "status_counts": all_codes, "errors": sum(v for k, v in all_codes.items() if k != "200"),
            "rejected_503": all_codes.get("503", 0), "acc_5cm_5deg_served": acc,
            "rss_bytes": {"start": rss[0], "end": rss[-1], "max": max(rss)}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", type=Path, required=True, help="7-Scenes-format scene (its test frames are sent)")
    p.add_argument("--model", type=Path, required=True, help="model trained on the scene")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--seconds", type=float, default=120.0, help="per client count")
    p.add_argument("--frames", type=int, default=60, help="test frames sent round-robin (evenly spaced)")
    p.add_argument("--workers", type=int, default=0, help="the server's --workers (0: its default, one per core)")
    p.add_argument("--inprocess-seconds", type=float, default=30.0, help="length of the in-process throughput run")
    p.add_argument("--server-arg", action="append", default=[], help="another flag for sceneloc serve (repeatable)")
    common.add_results_argument(p)
    args = p.parse_args(argv)

    scene = load_scene(args.scene)
    frames = common.evenly_spaced(scene.test, args.frames)
    bodies = [f.color_path.read_bytes() for f in frames]
    workers = args.workers or cpu_threads()
    threads = max(1, cpu_threads() // workers)
    print(f"in-process: {len(frames)} frames, {workers} worker(s) x {threads} thread(s)", file=sys.stderr, flush=True)
    base = in_process(args.model, frames, bodies, scene.K, workers, threads, args.inprocess_seconds)
    print(f"  {base}", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "server.log"
        proc, url = start_server(args.model, args.workers, log, args.server_arg)
        try:
            health = httpx.get(f"{url}/healthz").json()
            name = httpx.get(f"{url}/v1/scenes").json()["scenes"][0]["name"]
            for b in bodies[:3]:  # warm-up
                httpx.post(f"{url}/v1/scenes/{name}/localize", content=b, headers={"Content-Type": "image/png"})
            phases = []
            for n in args.clients:
                print(f"{n} client(s) for {args.seconds:g} s", file=sys.stderr, flush=True)
                phases.append(load_phase(url, name, bodies, frames, n, args.seconds, proc.pid))
                print(f"  {phases[-1]}", file=sys.stderr, flush=True)
            metrics = httpx.get(f"{url}/metrics").text
        finally:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        server_log = log.read_text()[-4000:]
    # the in-process query time once more: on a shared machine the load may have changed while the server ran
    again = in_process(args.model, frames, bodies, scene.K, workers, threads, 0.0)
    base["query_ms_worker_threads_after"] = again["query_ms_worker_threads"]
    one = next((ph for ph in phases if ph["clients"] == 1), None)
    four = next((ph for ph in phases if ph["clients"] == 4), None)
    checks = {
        "p50_overhead_ms_at_1_client": None if one is None or one["latency_ms"]["p50"] is None else
        round(one["latency_ms"]["p50"] - base["query_ms_worker_threads"]["p50"], 2),
        "throughput_share_at_4_clients": None if four is None else
        round(four["throughput_qps"] / base["throughput_qps"], 3),
        "errors_total": sum(ph["errors"] for ph in phases),
        "rss_growth_bytes": phases[-1]["rss_bytes"]["end"] - phases[0]["rss_bytes"]["start"] if phases else None,
    }
    print(f"checks: {checks}", file=sys.stderr)
    path = common.write_results(common.results_path("bench_serve", args.results), {
        "scene": str(args.scene), "model": str(args.model), "frames": len(frames), "seconds_per_phase": args.seconds,
        "server": health, "in_process": base, "phases": phases, "checks": checks,
        "server_metrics_tail": metrics[-3000:], "server_log_tail": server_log}, device="cpu")
    print(f"-> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
